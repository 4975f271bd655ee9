"""Running a compiled recipe: the runner (its lifecycle) and the sequencer (the steps in order),
the device set, the step policy (retry, skip, suspend or fail), the supervisor (safe points,
pauses, ``watch:`` suspensions, the operator), the run's state, run control, signals, ``watch:``
conditions, pre-flight, resume, re-execution and a step run on its own."""
