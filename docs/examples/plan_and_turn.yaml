# docs/examples/plan_and_turn.yaml
# Plan the platform's move from two known vectors and make it; no image is taken. With
# --json, `truth` shows the simulated hole after the turn (hole_vector_final).
name: plan_and_turn
vars:
  hole: [-0.0599, 0.1073, 0.9924]     # directions in the manipulator frame M; normalised
  tube: [0.0303, 0.0115, 0.9995]
  tolerance_deg: 0.05
devices:
  bench: {use: sim.bench, with: {hole: {vector: "${vars.hole}"}, tube: {vector: "${vars.tube}"}}}
  platform: {use: sim.platform}
steps:
  - id: plan
    use: compute_alignment
    with: {hole: "${vars.hole}", tube: "${vars.tube}", platform: platform}
  - id: turn
    use: rotate
    when: ${plan.reachable and plan.angle_deg > vars.tolerance_deg}
    with: {platform: platform, angles_deg: ["${plan.theta_x_deg}", "${plan.theta_y_deg}"]}
outputs:
  angle_deg: ${plan.angle_deg}
  exact_deg: ${plan.exact_deg}
  small_angle_deg: ${plan.small_angle_deg}
  platform_deg: ${turn.angles_deg}
