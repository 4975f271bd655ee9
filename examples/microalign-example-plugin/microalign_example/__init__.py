"""An example microalign plugin: the ``example.sharpness`` step and the ``example.ring_light``
device. The entry point ``[project.entry-points.microalign] example = "microalign_example.plugin"``
makes every ``microalign`` command load it once the package is installed."""

__version__ = "0.1.0"
