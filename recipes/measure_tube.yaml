# Measure the tube's pose on the simulated bench (docs/method.md, Eqs. 4-5), fully automatically.
#
# The tube is sharp over only ~7 um of its length at any focus position. The paper focused on
# a lower part (A1) and on another part (B) and took the centre of each sharp stretch on the
# centreline; here each camera sweeps its focus stage through ten positions, the detector finds
# the sharp stretch in every frame where one is in view, and all the stretch centres are put on
# one centreline fitted through the frames. The first and last of them are A1 and B.
#
#   microalign run recipes/measure_tube.yaml --dry-run
name: measure_tube
description: Measure the tube vector with two cameras (tip-side point to body-side point).
calibration: paper     # the shipped calibration by name (the paper's); a file: ./bench.yaml

vars:
  seed: 1
  tube_direction: [0.0303, 0.0115, 0.9995]     # the paper's tube (M), from the tip to the body
  sweep_um: [120, 140, 160, 180, 200, 220, 240, 260, 280, 300]   # behind the equator

devices:
  bench: {use: sim.bench, with: {seed: "${vars.seed}", tube: {vector: "${vars.tube_direction}"}}}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  focus_R: {use: sim.focus_stage, with: {camera: R}}

steps:
  # The sphere's disc is where the tube is not: fit it first, then look outside it.
  - id: equator_L
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
  - id: edge_L
    use: select
    with: {camera: cam_L, detector: sphere_edge, calibration: L}
  - id: sphere_L
    use: fit
    with: {points: "${edge_L.points_px}", model: circle, camera: cam_L, calibration: L, ransac_threshold_um: 0.5, expected_radius_um: 250}
  - id: tube_L
    use: select
    with:
      camera: cam_L
      detector: tube
      calibration: L
      stage: focus_L
      stack_um: ${vars.sweep_um}
      region: {outside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px + 30}"}}

  - id: equator_R
    use: focus
    with: {camera: cam_R, stage: focus_R, range_um: 30, max_frames: 8}
  - id: edge_R
    use: select
    with: {camera: cam_R, detector: sphere_edge, calibration: R}
  - id: sphere_R
    use: fit
    with: {points: "${edge_R.points_px}", model: circle, camera: cam_R, calibration: R, ransac_threshold_um: 0.5, expected_radius_um: 250}
  - id: tube_R
    use: select
    with:
      camera: cam_R
      detector: tube
      calibration: R
      stage: focus_R
      stack_um: ${vars.sweep_um}
      region: {outside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px + 30}"}}

  - id: tube
    use: measure
    with:
      name: tube_vector
      cameras:
        L: {camera: cam_L, from_px: "${tube_L.first_px}", to_px: "${tube_L.last_px}", sigma_px: 0.03}
        R: {camera: cam_R, from_px: "${tube_R.first_px}", to_px: "${tube_R.last_px}", sigma_px: 0.03}

outputs:
  tube_vector: ${tube.vector}
  uncertainty_deg: ${tube.uncertainty_deg}
  plane_angle_deg: ${tube.plane_angle_deg}
