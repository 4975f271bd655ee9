"""Rerun for microalign: the observer writing every run to ``run.rrd`` (:mod:`.observer`), the
viewer launcher (:mod:`.viewer`) and the ``replay`` command (:mod:`.replay`). Only the observer
imports rerun, and only when a recorded run starts."""
