# Measure the hole's pose on the simulated bench (docs/method.md, Eqs. 1-3), fully automatically.
#
# Per camera: focus on the sphere's equator and fit a circle to its silhouette (the sphere
# centre O1's image); find the hole, blurred, in one frame focused behind the equator; predict
# its focus from where it lies on the sphere (a focus search over the whole disc is swamped by
# the disc's own texture); take a focus stack there, find the rim line in each part's sharpest
# frame and fit an ellipse (the hole centre A's image). Then `measure` turns the two image
# vectors O1 -> A into the hole vector.
#
#   microalign run recipes/measure_hole.yaml --dry-run
#   microalign run recipes/measure_hole.yaml --dry-run --set vars.hole_direction=[0.1,0.2,1]
name: measure_hole
description: Measure the hole vector with two cameras (sphere centre to hole centre).
calibration: paper     # the shipped calibration by name (the paper's); a file: ./bench.yaml

vars:
  seed: 1                                        # the bench's noise seed
  hole_direction: [-0.0599, 0.1073, 0.9924]      # the paper's hole (M); the bench normalises it
  hole_search_um: 140                            # where to look for the hole, blurred: behind the equator

devices:
  bench: {use: sim.bench, with: {seed: "${vars.seed}", hole: {vector: "${vars.hole_direction}"}}}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  focus_R: {use: sim.focus_stage, with: {camera: R}}

steps:
  # ---- camera L: the sphere centre, then the hole centre
  - id: equator_L
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
  - id: edge_L
    use: select
    with: {camera: cam_L, detector: sphere_edge, calibration: L}
  - id: sphere_L
    use: fit
    with: {points: "${edge_L.points_px}", model: circle, camera: cam_L, calibration: L, ransac_threshold_um: 0.5, expected_radius_um: 250}
  - id: hole_seen_L
    use: select
    description: The hole, blurred, in a frame focused midway through where it can be.
    with:
      camera: cam_L
      detector: hole_position
      calibration: L
      stage: focus_L
      center_um: "${equator_L.best_um + vars.hole_search_um}"
      region: {inside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px - 20}"}}
  - id: hole_focus_L
    use: predict_focus
    description: On a sphere whose centre is in focus, the hole's image position gives its depth.
    with:
      calibration: L
      reference_um: ${equator_L.best_um}
      reference_px: ${sphere_L.center_px}
      point_px: ${hole_seen_L.center_px}
      distance_um: 249.8
  - id: rim_points_L
    use: select
    with:
      camera: cam_L
      detector: hole
      calibration: L
      stage: focus_L
      center_um: ${hole_focus_L.focus_um}
      region: {inside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px - 20}"}}
  - id: rim_L
    use: fit
    with:
      {points: "${rim_points_L.points_px}", model: ellipse, camera: cam_L, calibration: L, ransac_threshold_um: 0.3,
       expected_radius_um: 10, expected_tilt_deg: "${hole_focus_L.tilt_deg}", expected_azimuth_deg: "${hole_focus_L.azimuth_deg}"}

  # ---- camera R: the same
  - id: equator_R
    use: focus
    with: {camera: cam_R, stage: focus_R, range_um: 30, max_frames: 8}
  - id: edge_R
    use: select
    with: {camera: cam_R, detector: sphere_edge, calibration: R}
  - id: sphere_R
    use: fit
    with: {points: "${edge_R.points_px}", model: circle, camera: cam_R, calibration: R, ransac_threshold_um: 0.5, expected_radius_um: 250}
  - id: hole_seen_R
    use: select
    description: The hole, blurred, in a frame focused midway through where it can be.
    with:
      camera: cam_R
      detector: hole_position
      calibration: R
      stage: focus_R
      center_um: "${equator_R.best_um + vars.hole_search_um}"
      region: {inside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px - 20}"}}
  - id: hole_focus_R
    use: predict_focus
    description: On a sphere whose centre is in focus, the hole's image position gives its depth.
    with:
      calibration: R
      reference_um: ${equator_R.best_um}
      reference_px: ${sphere_R.center_px}
      point_px: ${hole_seen_R.center_px}
      distance_um: 249.8
  - id: rim_points_R
    use: select
    with:
      camera: cam_R
      detector: hole
      calibration: R
      stage: focus_R
      center_um: ${hole_focus_R.focus_um}
      region: {inside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px - 20}"}}
  - id: rim_R
    use: fit
    with:
      {points: "${rim_points_R.points_px}", model: ellipse, camera: cam_R, calibration: R, ransac_threshold_um: 0.3,
       expected_radius_um: 10, expected_tilt_deg: "${hole_focus_R.tilt_deg}", expected_azimuth_deg: "${hole_focus_R.azimuth_deg}"}

  # ---- both cameras: the hole vector
  - id: hole
    use: measure
    with:
      name: hole_vector
      cameras:
        L:
          camera: cam_L
          from_px: "${sphere_L.center_px}"
          from_sigma_px: "${sphere_L.center_sigma_px}"   # the fit's own
          to_px: "${rim_L.center_px}"
          to_sigma_px: "${rim_L.center_sigma_px}"
        R:
          camera: cam_R
          from_px: "${sphere_R.center_px}"
          from_sigma_px: "${sphere_R.center_sigma_px}"   # the fit's own
          to_px: "${rim_R.center_px}"
          to_sigma_px: "${rim_R.center_sigma_px}"

outputs:
  hole_vector: ${hole.vector}
  uncertainty_deg: ${hole.uncertainty_deg}
  plane_angle_deg: ${hole.plane_angle_deg}
