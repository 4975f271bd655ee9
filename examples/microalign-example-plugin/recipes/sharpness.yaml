# How sharp the sphere's silhouette is 50 um out of focus, and after autofocus: the example
# plugin's step and device on the simulated bench.
#
#   microalign run recipes/sharpness.yaml --dry-run
name: example_sharpness
description: Score the silhouette's sharpness out of focus and in focus, with the ring light on.

vars:
  seed: 1
  box: [1000, 150, 1140, 250]   # px: a stretch of camera L's silhouette, clear of hole and tube

devices:
  bench: {use: sim.bench, with: {seed: "${vars.seed}", cameras: {L: {focus_initial_um: 50}}}}
  cam_L: {use: sim.camera, with: {camera: L}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  ring: {use: example.ring_light, with: {intensity_pct: 40, settle_s: 0.05}}

steps:
  - id: blurred
    use: example.sharpness
    with: {camera: cam_L, box_px: "${vars.box}", light: ring}
  - id: equator
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 80, max_frames: 12, region: {box_px: "${vars.box}"}}
  - id: sharp
    use: example.sharpness
    with: {camera: cam_L, box_px: "${vars.box}", light: ring, light_pct: 75}

outputs:
  blurred_tenengrad: ${blurred.tenengrad}
  sharp_tenengrad: ${sharp.tenengrad}
  gain: ${sharp.tenengrad / blurred.tenengrad}
  focus_um: ${equator.best_um}
  light_pct: ${sharp.light_pct}
