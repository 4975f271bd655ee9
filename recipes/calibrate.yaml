# The cameras calibrate themselves (docs/method.md, "Calibration"): the manipulator moves
# the tube tip through nine known positions (the centre and corners of a box of +-30 um, 60 um
# above where the tip starts),
# each camera locates the tip sub-pixel in a frame focused on it, and least squares with
# [n o a] kept a rotation gives each camera's axes and scales, with their uncertainties.
# The result is written to the run's folder as calibration.yaml; use it with
#
#   microalign run recipes/align_tube_to_hole.yaml --set calibration=$PWD/logs/<run>/calibration.yaml
# (a relative path is taken from the recipe's folder, as the recipe's own calibration: is)
#
# The recipe's own calibration (the paper's) is only the prior that says where the tip will be
# in focus after each move.
name: calibrate
description: Calibrate both cameras from known moves of the tube tip.
calibration: paper     # the shipped calibration by name (the paper's); a file: ./bench.yaml

vars:
  seed: 1
  step_um: 30          # the size of the pattern

devices:
  bench: {use: sim.bench, with: {seed: "${vars.seed}"}}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  focus_R: {use: sim.focus_stage, with: {camera: R}}
  manipulator: {use: sim.manipulator}

steps:
  # The sphere's disc, so that the tube is looked for outside it.
  - id: equator_L
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
  - id: edge_L
    use: select
    with: {camera: cam_L, detector: sphere_edge, calibration: L}
  - id: sphere_L
    use: fit
    with: {points: "${edge_L.points_px}", model: circle, camera: cam_L, calibration: L, ransac_threshold_um: 0.5, expected_radius_um: 250}
  - id: equator_R
    use: focus
    with: {camera: cam_R, stage: focus_R, range_um: 30, max_frames: 8}
  - id: edge_R
    use: select
    with: {camera: cam_R, detector: sphere_edge, calibration: R}
  - id: sphere_R
    use: fit
    with: {points: "${edge_R.points_px}", model: circle, camera: cam_R, calibration: R, ransac_threshold_um: 0.5, expected_radius_um: 250}

  - id: cal
    use: calibrate
    with:
      manipulator: manipulator
      step_um: ${vars.step_um}
      cameras:
        L:
          camera: cam_L
          stage: focus_L
          region: {outside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px + 30}"}}
        R:
          camera: cam_R
          stage: focus_R
          region: {outside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px + 30}"}}

outputs:
  file: ${cal.file}
  rms_px_L: ${cal.cameras.L.rms_px}
  rms_px_R: ${cal.cameras.R.rms_px}
  axis_sigma_deg_L: ${cal.cameras.L.axis_sigma_deg}
  axis_sigma_deg_R: ${cal.cameras.R.axis_sigma_deg}
  scale_um_per_px_L: ${cal.cameras.L.scale_um_per_px}
  scale_um_per_px_R: ${cal.cameras.R.scale_um_per_px}
