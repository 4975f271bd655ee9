"""Serial-port device drivers (Sutter MP-285, Zaber ASCII) and their emulators.

``transport.py`` is the only module that imports pyserial. ``mp285.py`` and ``zaber.py`` hold
pure encode/parse functions and the device classes; ``emulators/`` answers the same wire
protocols on pseudo-terminals, backed by the simulated bench, with fault injection.
"""
