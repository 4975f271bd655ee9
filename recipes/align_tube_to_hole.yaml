# The whole procedure of the paper, automatic and closed-loop, on the simulated bench:
# measure the hole's pose and the tube's, turn the platform so that the hole points along the
# tube, then re-measure the hole and correct until they agree within the tolerance.
#
#   make demo          # this recipe, --dry-run, with its result printed
#   microalign run recipes/align_tube_to_hole.yaml --dry-run --set vars.seed=7 \
#       --set vars.hole_direction=[0.1,-0.2,1] --set vars.tube_direction=[0.05,0,1]
#
# Per camera (L, R): focus on the sphere's equator and fit its silhouette (sphere centre);
# focus on the hole inside the sphere's disc and fit its rim from a focus stack (hole centre);
# sweep the focus along the tube and fit its centreline (two points on it). `measure` makes the
# hole and tube vectors from the two cameras; `compute_alignment` solves the platform's two-axis
# rotation exactly (the paper's small-angle rule is reported beside it); `rotate` moves.
name: align_tube_to_hole
description: Measure hole and tube, rotate the sphere until the hole points along the tube.
calibration: paper     # the shipped calibration by name (the paper's); a file: ./bench.yaml

vars:
  seed: 1                                      # the bench's noise seed
  hole_direction: [-0.0599, 0.1073, 0.9924]    # true hole direction (M) at the start; normalised
  tube_direction: [0.0303, 0.0115, 0.9995]     # true tube direction (M), tip to body; normalised
  tolerance_deg: 0.05                          # the loop stops when hole and tube agree this well
  hole_search_um: 140                          # where to look for the hole, blurred: behind the equator
  tube_sweep_um: [30, 55, 80, 105, 130]         # tube sweep: focus offsets from the hole's focus

devices:
  bench:
    use: sim.bench
    with:
      seed: ${vars.seed}
      hole: {vector: "${vars.hole_direction}"}
      tube: {vector: "${vars.tube_direction}"}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  focus_R: {use: sim.focus_stage, with: {camera: R}}
  platform: {use: sim.platform}

steps:
  # ---------------------------------------------------------------- camera L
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
  - id: tube_L
    use: select
    with:
      camera: cam_L
      detector: tube
      calibration: L
      stage: focus_L
      center_um: ${hole_focus_L.focus_um}
      stack_um: ${vars.tube_sweep_um}
      region: {outside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px + 30}"}}

  # ---------------------------------------------------------------- camera R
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
  - id: tube_R
    use: select
    with:
      camera: cam_R
      detector: tube
      calibration: R
      stage: focus_R
      center_um: ${hole_focus_R.focus_um}
      stack_um: ${vars.tube_sweep_um}
      region: {outside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px + 30}"}}

  # ---------------------------------------------------------------- poses and the first move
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
  - id: tube
    use: measure
    with:
      name: tube_vector
      cameras:
        L: {camera: cam_L, from_px: "${tube_L.first_px}", to_px: "${tube_L.last_px}", sigma_px: 0.03}
        R: {camera: cam_R, from_px: "${tube_R.first_px}", to_px: "${tube_R.last_px}", sigma_px: 0.03}
  - id: plan
    use: compute_alignment
    with: {hole: "${hole.vector}", tube: "${tube.vector}", platform: platform}
  # Once turned, the hole centre lies (nearly) along the tube, 249.8 um from the sphere centre:
  # its focus is known without a search.
  - id: expect_L
    use: predict_focus
    with: {calibration: L, reference_um: "${equator_L.best_um}", vector: "${tube.vector}", distance_um: 249.8}
  - id: expect_R
    use: predict_focus
    with: {calibration: R, reference_um: "${equator_R.best_um}", vector: "${tube.vector}", distance_um: 249.8}
  - id: turn
    use: rotate
    with: {platform: platform, angles_deg: ["${plan.theta_x_deg}", "${plan.theta_y_deg}"]}

  # ---------------------------------------------------------------- closed loop on the hole
  - id: closed_loop
    description: Re-measure the hole; correct until it agrees with the tube.
    repeat:
      max: 3
      until: ${check.within}
      steps:
        - id: rerim_points_L
          use: select
          with:
            camera: cam_L
            detector: hole
            calibration: L
            stage: focus_L
            center_um: ${expect_L.focus_um}
            region: {inside: {center_px: "${sphere_L.center_px}", radius_px: "${sphere_L.radius_px - 20}"}}
        - id: rerim_L
          use: fit
          with:
            {points: "${rerim_points_L.points_px}", model: ellipse, camera: cam_L, calibration: L, ransac_threshold_um: 0.3,
             expected_radius_um: 10, expected_tilt_deg: "${expect_L.tilt_deg}", expected_azimuth_deg: "${expect_L.azimuth_deg}"}
        - id: rerim_points_R
          use: select
          with:
            camera: cam_R
            detector: hole
            calibration: R
            stage: focus_R
            center_um: ${expect_R.focus_um}
            region: {inside: {center_px: "${sphere_R.center_px}", radius_px: "${sphere_R.radius_px - 20}"}}
        - id: rerim_R
          use: fit
          with:
            {points: "${rerim_points_R.points_px}", model: ellipse, camera: cam_R, calibration: R, ransac_threshold_um: 0.3,
             expected_radius_um: 10, expected_tilt_deg: "${expect_R.tilt_deg}", expected_azimuth_deg: "${expect_R.azimuth_deg}"}
        - id: rehole
          use: measure
          with:
            name: hole_vector
            cameras:
              L:
                camera: cam_L
                from_px: "${sphere_L.center_px}"
                from_sigma_px: "${sphere_L.center_sigma_px}"   # the fit's own
                to_px: "${rerim_L.center_px}"
                to_sigma_px: "${rerim_L.center_sigma_px}"
              R:
                camera: cam_R
                from_px: "${sphere_R.center_px}"
                from_sigma_px: "${sphere_R.center_sigma_px}"   # the fit's own
                to_px: "${rerim_R.center_px}"
                to_sigma_px: "${rerim_R.center_sigma_px}"
        - id: check
          use: verify
          with: {hole: "${rehole.vector}", tube: "${tube.vector}", tolerance_deg: "${vars.tolerance_deg}"}
        - id: replan
          use: compute_alignment
          when: ${not check.within}
          with: {hole: "${rehole.vector}", tube: "${tube.vector}", platform: platform}
        - id: returns
          use: rotate
          when: ${not check.within}
          with: {platform: platform, angles_deg: ["${replan.theta_x_deg}", "${replan.theta_y_deg}"]}

outputs:
  hole_vector: ${hole.vector}
  tube_vector: ${tube.vector}
  initial_angle_deg: ${plan.angle_deg}
  theta_x_deg: ${plan.theta_x_deg}
  theta_y_deg: ${plan.theta_y_deg}
  final_angle_deg: ${check.angle_deg}
  iterations: ${closed_loop.iterations}
