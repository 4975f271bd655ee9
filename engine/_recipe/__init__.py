"""The recipe language: located YAML, the models, ``${...}`` expressions, static types, the
checker and the compiled form the runner executes. Knows runs and records only by name."""
