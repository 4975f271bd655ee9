# The two commands a newcomer runs: `make demo` and `make test`. Each brings .venv up to date
# with uv.lock first (uv sync --locked), so every machine runs the same versions.
PYTHON     ?= python3
VENV       ?= .venv
BIN        := $(VENV)/bin
# uv itself, pinned, in a folder of its own (made with pip on first use); `make UV=uv` uses yours.
UV_VERSION := 0.13.15
UV         ?= .tools/bin/uv
# Use the machine's Python (never download one) and keep the environment where the Makefile says.
UV_ENV     := UV_PYTHON=$(PYTHON) UV_PYTHON_DOWNLOADS=never UV_PROJECT_ENVIRONMENT=$(VENV)

.PHONY: demo test test-latest check bench lint typecheck sync lock clean

.tools/bin/uv:
	$(PYTHON) -m venv .tools
	.tools/bin/python -m pip install --quiet --disable-pip-version-check "uv==$(UV_VERSION)"

# The locked environment: the project (editable) and its dev tools, exactly as uv.lock says,
# compiled to bytecode as it is installed. uv leaves that to the first import by default, and
# where PYTHONDONTWRITEBYTECODE is set (as on many CI images) every process would compile numpy,
# scipy, rerun and the rest again: about 2 s of each `microalign run`.
sync: $(UV)
	$(UV_ENV) $(UV) sync --locked --extra dev --quiet --compile-bytecode

# The whole closed-loop alignment on the simulated bench; prints each step and the result.
demo: sync
	$(BIN)/microalign run align_tube_to_hole --dry-run

test: sync
	@$(MAKE) --no-print-directory check

# Everything `make test` checks, against whatever $(VENV) holds. The tests run on every core
# (pytest-xdist), the ones marked slow handed out first (tests/conftest.py) and idle workers
# taking over queued tests (worksteal). Measured on 2 cores, from fresh clones: loadscope 484 s,
# worksteal 475 s, load 536 s, 4 workers 511 s (they only contend). The project's own modules
# are compiled first, as sync compiles the installed ones: most tests start `microalign` processes.
check: typecheck
	$(BIN)/python -m compileall -q microalign engine plugins devices tests examples benchmarks
	$(BIN)/lint-imports
	$(BIN)/ruff check .
	$(BIN)/pytest -q -n auto --dist worksteal

# The same checks in a fresh .venv-latest with the newest releases the bounds in pyproject.toml
# allow, ignoring uv.lock: tells early that an upgrade breaks something, before the lock moves.
test-latest: $(UV)
	rm -rf .venv-latest
	$(UV_ENV) $(UV) venv --quiet .venv-latest
	VIRTUAL_ENV=.venv-latest $(UV_ENV) $(UV) pip install --quiet --upgrade -e '.[dev]'
	@$(MAKE) --no-print-directory check VENV=.venv-latest

# Move the lock to the newest releases the bounds allow (then run make test and commit uv.lock).
lock: $(UV)
	$(UV_ENV) $(UV) lock --upgrade

bench: sync
	$(BIN)/python benchmarks/run.py

# The microalign/ folder is the installed package's shape (its engine, plugins, devices and
# recipes are links to the top-level folders): mypy checks it as it is installed.
typecheck:
	$(BIN)/mypy -p microalign

lint: sync
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) .venv-latest .tools .typecheck .pytest_cache .ruff_cache .hypothesis .import_linter_cache
