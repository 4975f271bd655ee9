# docs/examples/vector_maths.yaml
# Vector maths on the simulated bench: the hole centre from the sphere centre and the hole
# direction, a stand-off point 60 um out from it along the tube axis, and the angle between
# hole and tube that is still to correct.
name: vector_maths
vars:
  sphere_um: [0, 0, 0]
  radius_um: 250
  hole: [-0.0599, 0.1073, 0.9924]     # directions in the manipulator frame M
  tube: [0.0303, 0.0115, 0.9995]      # from the tip towards the tube's body
  standoff_um: 60
devices:
  bench: {use: sim.bench}
  arm: {use: sim.manipulator}
steps:
  - id: approach
    use: move
    with:
      manipulator: arm
      to: ${vars.sphere_um + vars.radius_um * normalize(vars.hole) + vars.standoff_um * normalize(vars.tube)}
  - id: report
    use: message
    with: {text: "tip ${norm(approach.position_um - vars.sphere_um)} um from the centre, ${angle_deg(vars.hole, vars.tube)} deg off the hole"}
outputs:
  tip_um: ${approach.position_um}
  standoff_um: ${norm(approach.position_um - vars.radius_um * normalize(vars.hole))}
  misalignment_deg: ${angle_deg(vars.hole, vars.tube)}
  axis: ${normalize(cross(vars.hole, vars.tube))}
