# A short tour of the simulated two-microscope bench: one frame from each camera, no alignment.
# Run it with `microalign run recipes/bench_tour.yaml` (every device is simulated: no hardware
# moves, with or without --dry-run). It is not `make demo`, which dry-runs the whole closed-loop
# alignment, recipes/align_tube_to_hole.yaml.
#
# The bench renders what cameras L and R see of the 500 um sphere, its 20 um hole and the
# 17 um tube; this recipe grabs a frame from each and reports. Replay it with
# `microalign replay RUN` (RUN: its folder logs/<run>, or its run id or the start of one), or
# add `--web` to get the web viewer's URL.
name: bench_tour
description: Grab both simulated cameras and report what they saw.

vars:
  seed: 1            # the bench's noise seed: same seed, same frames

devices:
  bench: {use: sim.bench, with: {seed: "${vars.seed}"}}
  cam_l: {use: sim.camera, with: {camera: L}}
  cam_r: {use: sim.camera, with: {camera: R}}

steps:
  - id: shot_l
    use: grab
    with: {camera: cam_l}

  - id: shot_r
    use: grab
    with: {camera: cam_r}

  - id: report
    use: message
    with:
      text: "L: ${shot_l.width_px} x ${shot_l.height_px} px, mean grey ${shot_l.mean}; R: mean grey ${shot_r.mean}"

outputs:
  image_size_px: "${shot_l.width_px} x ${shot_l.height_px}"
  mean_grey_l: ${shot_l.mean}
  mean_grey_r: ${shot_r.mean}
