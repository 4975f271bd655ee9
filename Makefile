# The two commands a newcomer runs: `make demo` and `make test`. Each creates .venv first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench lint typecheck clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The whole closed-loop alignment on the simulated bench; prints each step and the result.
demo: $(STAMP)
	$(BIN)/microalign run recipes/align_tube_to_hole.yaml --dry-run

test: $(STAMP) typecheck
	$(BIN)/lint-imports
	$(BIN)/ruff check .
	$(BIN)/pytest -q

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py

# mypy does not understand setuptools' package-dir mapping: give it a tree shaped like the
# installed namespace package, made of symlinks.
typecheck: $(STAMP)
	mkdir -p .typecheck/microalign
	for d in engine plugins devices; do ln -sfn ../../$$d .typecheck/microalign/$$d; done
	MYPYPATH=.typecheck $(BIN)/mypy --namespace-packages --explicit-package-bases \
		-p microalign.engine -p microalign.plugins -p microalign.devices

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis .import_linter_cache
