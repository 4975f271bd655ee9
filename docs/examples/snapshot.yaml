# docs/examples/snapshot.yaml
name: snapshot
description: Grab one frame from the simulated camera L and report its mean grey level.
devices:
  bench: {use: sim.bench, with: {seed: 1}}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
  - id: report
    use: message
    with: {text: "L: ${shot.width_px} x ${shot.height_px} px, mean grey ${shot.mean}"}
outputs:
  mean_grey: ${shot.mean}
