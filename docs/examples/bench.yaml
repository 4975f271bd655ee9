# docs/examples/bench.yaml
# The whole simulated bench: one world (sim.bench) and the devices that belong to it.
name: bench
devices:
  bench:
    use: sim.bench
    with:
      seed: 3                                 # the noise seed: same seed, same frames
      hole: {vector: [0.1, -0.2, 1]}          # normalised by the bench
      tube: {vector: [0.05, 0, 1]}
  cam_L: {use: sim.camera, with: {camera: L}}
  cam_R: {use: sim.camera, with: {camera: R}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
  focus_R: {use: sim.focus_stage, with: {camera: R, speed_um_per_s: 500}}   # moves take time
  manipulator: {use: sim.manipulator}
  platform: {use: sim.platform}
steps:
  - id: shot_L
    use: grab
    with: {camera: cam_L}
  - id: shot_R
    use: grab
    with: {camera: cam_R}
outputs:
  mean_grey_L: ${shot_L.mean}
  mean_grey_R: ${shot_R.mean}
