# docs/examples/expressions.yaml
name: expressions
vars:
  hole_search_um: 140
  tube_direction: [0.0303, 0.0115, 0.9995]
devices:
  bench: {use: sim.bench}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
  - id: arithmetic
    use: message
    with: {text: "half the mean ${shot.mean / 2}, pixels ${shot.width_px * shot.height_px}"}
  - id: logic
    use: message
    with: {text: "bright ${shot.mean > 100}, 1280 wide and bright ${shot.width_px == 1280 and shot.mean > 100}"}
  - id: indexing
    use: message
    with: {text: "tube z ${vars.tube_direction[2]}, also ${vars.tube_direction[-1]}; $${vars.hole_search_um} is ${vars.hole_search_um}"}
outputs:
  mean_grey: ${shot.mean}                        # a number: the value itself
  size: "${shot.width_px} x ${shot.height_px}"   # text around ${...}: a string
  bright: ${shot.mean > 100}                     # a boolean
  search_at_um: ${vars.hole_search_um + 10}
  tube_z: ${vars.tube_direction[2]}
