# The alignment of align_tube_to_hole.yaml on the real bench: the same steps (a test keeps them
# identical), the devices on their real drivers. Ports and camera indices are vars:
#
#   microalign run recipes/align_tube_to_hole.hardware.yaml \
#       --set vars.manipulator_port=/dev/ttyUSB0 --set vars.zaber_port=/dev/ttyUSB1 \
#       --set vars.camera_L=0 --set vars.camera_R=1
#
# Without hardware:
#   microalign run recipes/align_tube_to_hole.hardware.yaml --dry-run    # every device its fake
#   microalign run recipes/align_tube_to_hole.hardware.yaml --emulate    # the MP-285 and Zaber
#       drivers talk to protocol emulators on pseudo-terminals that move the simulated bench;
#       the cameras are the bench's, so the images follow the emulated motion
#
# The Zaber devices form one daisy chain on one port: device 1 the platform (axis 1 turns about
# x, axis 2 about y), devices 2 and 3 the focus stages of cameras L and R. Device position 0 of
# a focus stage is offset_um in the recipe's focus coordinates. The MP-285 holds the tube; the
# alignment only reads it back (it is stopped with everything else if the run fails).
name: align_tube_to_hole_hardware
description: The closed-loop alignment on the MP-285, Zaber and OpenCV camera drivers.
calibration: paper     # the shipped calibration by name (the paper's); a file: ./bench.yaml

vars:
  manipulator_port: /dev/ttyUSB0
  zaber_port: /dev/ttyUSB1
  camera_L: 0                                  # OpenCV camera index, video path or URL
  camera_R: 1
  seed: 1                                      # the simulated bench of --dry-run and --emulate
  hole_direction: [-0.0599, 0.1073, 0.9924]
  tube_direction: [0.0303, 0.0115, 0.9995]
  tolerance_deg: 0.05
  hole_search_um: 140
  tube_sweep_um: [30, 55, 80, 105, 130]

devices:
  bench:
    fake:
      use: sim.bench
      with:
        seed: ${vars.seed}
        hole: {vector: "${vars.hole_direction}"}
        tube: {vector: "${vars.tube_direction}"}
  manipulator:
    use: sutter.mp285
    with: {port: "${vars.manipulator_port}", speed_um_per_s: 500}
    fake: {use: sim.manipulator}
  platform:
    use: zaber.platform
    with:
      port: ${vars.zaber_port}
      x: {device: 1, axis: 1}
      y: {device: 1, axis: 2}
      limits_deg: [[-20, 20], [-20, 20]]
    fake: {use: sim.platform}
  focus_L:
    use: zaber.focus_stage
    with: {port: "${vars.zaber_port}", device: 2, offset_um: -5000, limits_um: [-5000, 5000]}
    fake: {use: sim.focus_stage, with: {camera: L}}
  focus_R:
    use: zaber.focus_stage
    with: {port: "${vars.zaber_port}", device: 3, offset_um: -5000, limits_um: [-5000, 5000]}
    fake: {use: sim.focus_stage, with: {camera: R}}
  cam_L:
    use: opencv.camera
    with: {source: "${vars.camera_L}", flush_frames: 2}
    fake: {use: sim.camera, with: {camera: L}}
  cam_R:
    use: opencv.camera
    with: {source: "${vars.camera_R}", flush_frames: 2}
    fake: {use: sim.camera, with: {camera: R}}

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
