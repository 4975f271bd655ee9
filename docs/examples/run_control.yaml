# docs/examples/run_control.yaml
# Run control on the simulated bench. The focus stage has a fault knob: its 4th move stalls
# (warning flag FS) and the flag stays set for 0.5 s. The watch suspends the run while it is
# set, then runs the interrupted focus search again. The snapshot may fail without failing the
# run; the operator confirms before the platform turns (a dry run answers yes).
name: run_control
devices:
  bench: {use: sim.bench}
  cam_L: {use: sim.camera, with: {camera: L}}
  focus_L: {use: sim.focus_stage, with: {camera: L, fault: {after: 3, lasts_s: 0.5}}}
  platform: {use: sim.platform}
watch:
  - device: focus_L
    flags: [FS]                 # stalled: suspend until the flag clears
    timeout_s: 30               # still set after 30 s: the run fails
steps:
  - id: equator
    use: focus
    with: {camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}
    retry: {max: 2, delay_s: 1, on: [measurement_error]}   # a flat curve: try twice more
  - id: snapshot
    use: grab
    with: {camera: cam_L}
    on_error: skip              # nothing below uses its outputs
  - id: ready
    use: confirm
    with: {message: "sphere clear of the tube?"}
  - id: turn
    use: rotate
    with: {platform: platform, angles_deg: [1.0, 0.5]}
outputs:
  focus_um: ${equator.best_um}
  platform_deg: ${turn.angles_deg}
