# docs/examples/sphere_centre.yaml
# Camera L: focus on the sphere's equator, find its silhouette, fit a circle in micrometres.
name: sphere_centre
calibration: paper         # shipped with microalign; a file would be ./my_bench.yaml
devices:
  bench: {use: sim.bench, with: {seed: 1}}
  cam_L: {use: sim.camera, with: {camera: L}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
steps:
  - id: equator_L
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
  - id: edge_L
    use: select
    with: {camera: cam_L, detector: sphere_edge, calibration: L}
  - id: sphere_L
    use: fit
    with: {points: "${edge_L.points_px}", model: circle, camera: cam_L, calibration: L, ransac_threshold_um: 0.5, expected_radius_um: 250}
outputs:
  focus_um: ${equator_L.best_um}
  centre_u_px: ${sphere_L.center_px[0]}
  centre_v_px: ${sphere_L.center_px[1]}
  radius_um: ${sphere_L.radius_um}
  rms_um: ${sphere_L.rms_um}
