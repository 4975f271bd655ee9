# docs/examples/when.yaml
name: when
vars:
  verbose: false
devices:
  bench: {use: sim.bench}
  cam_L: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
  - id: bright
    use: message
    when: ${shot.mean >= 100}
    with: {text: "bright: ${shot.mean}"}
  - id: dark
    use: message
    when: ${shot.mean < 100}
    with: {text: "dark: ${shot.mean}"}
  - id: details
    use: message
    when: ${vars.verbose}
    with: {text: "frame of ${shot.width_px} x ${shot.height_px} px"}
outputs:
  mean_grey: ${shot.mean}
