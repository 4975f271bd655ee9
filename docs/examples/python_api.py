# docs/examples/python_api.py
"""microalign from Python, as a notebook would use it: check a recipe, dry-run it on the
simulated bench while watching its steps, and read the result.

Run it whole (``python docs/examples/python_api.py``, from the repository's root) or cell by cell
in an editor that knows ``# %%`` cells (VS Code, PyCharm, Jupytext).
"""

# %% Where things are: the example recipes beside this file, the run records in a scratch folder
import tempfile
from pathlib import Path

import microalign

HERE = Path(__file__).resolve().parent if "__file__" in globals() else Path("docs/examples")
LOGS = Path(tempfile.mkdtemp(prefix="microalign-logs-"))

# %% Check a recipe (`microalign validate`): nothing is opened, nothing is run
recipe = microalign.load(HERE / "snapshot.yaml")
print(f"{recipe.name}: steps {list(recipe.steps)}, devices {sorted(recipe.devices)}")

# %% A recipe that does not check raises RecipeError: one FILE:LINE:COL line per problem
try:
    microalign.load(HERE / "snapshot.yaml", set={"devices.bench.with.seed": "three"})
except microalign.RecipeError as exc:
    print(exc)


# %% Watch a run live: an observer is any object with hook implementations
class Progress:
    @microalign.hookimpl
    def microalign_step_finished(self, step, result):
        print(f"  {step.id} ({step.use}): {result.status} in {result.duration_s:.3f} s")


# %% Dry-run it on the simulated bench, with another noise seed; without dry_run=True the run
# opens the real devices the recipe names. The Rerun recording is left out here ("rrd": False):
# by default run.rrd is written into the run's folder, as `microalign run` does.
result = microalign.run(
    HERE / "snapshot.yaml",
    dry_run=True,
    set={"devices.bench.with.seed": 2},
    logs=LOGS,
    observers=[Progress()],
    options={"recorder": {"rrd": False}},
)
print(result.status, result.outputs)

# %% What the run left: its folder, each step's outputs, and its events
print(result.run_dir.name, result.steps["shot"]["mean"])
print([e["event"] for e in result.events(values=False)][:4])
