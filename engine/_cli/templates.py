"""Starting files that ``microalign new`` writes: commented, and valid as they are."""

from __future__ import annotations

__all__ = ["recipe_template"]

_RECIPE = """\
# {name}: a microalign recipe. Check it with `microalign validate {name}.yaml`; run it on the
# simulated bench with `microalign run {name}.yaml --dry-run`; replay the run with
# `microalign replay logs/<run>`. The guide is docs/recipes.md, every step and device type is
# in docs/reference.md (or `microalign plugins`).
name: {name}
description: What this recipe is for.

# Values the steps use as ${{vars.NAME}}; change them per run with --set vars.NAME=VALUE.
vars:
  seed: 1                 # the simulated bench's noise seed: same seed, same frames

# Devices by name. The simulated bench (sim.*) needs no hardware. A real device is written
#   cam_L: {{use: HARDWARE_TYPE, with: {{...}}, fake: {{use: sim.camera, with: {{camera: L}}}}}}
# and --dry-run then uses its fake.
devices:
  bench: {{use: sim.bench, with: {{seed: "${{vars.seed}}"}}}}
  cam_L: {{use: sim.camera, with: {{camera: L}}}}
  focus_L: {{use: sim.focus_stage, with: {{camera: L}}}}

# Steps run in order; a step's outputs are ${{STEP_ID.OUTPUT}} in the steps after it.
steps:
  - id: sharp
    use: focus                # autofocus camera L on the sphere's equator
    with: {{camera: cam_L, stage: focus_L, range_um: 30, max_frames: 8}}

  - id: shot
    use: grab                 # one frame, kept in the run's record
    with: {{camera: cam_L}}

  - id: report
    use: message
    with:
      text: "best focus ${{sharp.best_um}} um after ${{sharp.frames}} frames; mean grey ${{shot.mean}}"

# What the run reports (printed at the end, and in summary.json).
outputs:
  focus_um: ${{sharp.best_um}}
  mean_grey: ${{shot.mean}}
"""


def recipe_template(name: str) -> str:
    """A recipe named ``name`` that validates and dry-runs on the simulated bench."""
    return _RECIPE.format(name=name)
