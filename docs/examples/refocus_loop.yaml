# docs/examples/refocus_loop.yaml
# Camera L's focus stage starts 70 um from the equator's focus. Each iteration searches
# +-20 um around where the stage is and leaves it at the sharpest frame; the loop ends when
# the peak lies inside the window.
name: refocus_loop
vars:
  seed: 1
  start_um: 70
devices:
  bench:
    use: sim.bench
    with:
      seed: ${vars.seed}
      cameras: {L: {focus_initial_um: "${vars.start_um}"}}
  cam_L: {use: sim.camera, with: {camera: L}}
  focus_L: {use: sim.focus_stage, with: {camera: L}}
steps:
  - id: search
    description: Move the search window until the focus peak lies inside it.
    repeat:
      max: 5
      until: ${equator.converged}
      fail_if_not_converged: true
      steps:
        - id: equator
          use: focus
          with: {camera: cam_L, stage: focus_L, range_um: 20, max_frames: 6, require_converged: false}
        - id: note
          use: message
          with: {text: "best ${equator.best_um} um, converged ${equator.converged}"}
outputs:
  best_um: ${equator.best_um}
  iterations: ${search.iterations}
  converged: ${search.converged}
