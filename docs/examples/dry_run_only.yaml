# docs/examples/dry_run_only.yaml
# cam_L has no `use:`: it exists only in dry runs, where its `fake:` is opened.
name: dry_run_only
devices:
  bench: {use: sim.bench}
  cam_L:
    fake: {use: sim.camera, with: {camera: L}}
steps:
  - id: shot
    use: grab
    with: {camera: cam_L}
outputs:
  mean_grey: ${shot.mean}
