"""The simulated two-microscope bench: a world with ground truth and the sim.* devices.

- :mod:`~microalign.devices.sim.params`: the ``sim.bench`` parameters (pydantic, checked);
- :mod:`~microalign.devices.sim.world`: the scene's fixed geometry, the state of every axis,
  frames (seeded noise) and ``truth()``;
- :mod:`~microalign.devices.sim.scene`: the immutable snapshot the renderer draws, the
  projection of docs/method.md, and the blur primitives;
- :mod:`~microalign.devices.sim.render`: image formation, a pure function of a snapshot and a
  ``numpy.random.Generator``;
- :mod:`~microalign.devices.sim.plugins`: the device types ``sim.bench``, ``sim.camera``,
  ``sim.focus_stage``, ``sim.manipulator``, ``sim.platform``.

It shares no code with the measurement (``microalign.plugins.vision``/``geometry``).
See docs/simulator.md.
"""
