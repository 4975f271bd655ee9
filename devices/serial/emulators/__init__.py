"""Emulators answering the MP-285 and Zaber ASCII wire protocols on pseudo-terminals.

Each emulator is backed by a device object satisfying an engine Protocol (a simulated
manipulator, focus stage or platform), so moves sent over the wire move the simulated bench and
the simulated cameras see them. Faults (:class:`~.pty.Fault`) are injected per command.
"""

from microalign.devices.serial.emulators.pty import FAULT_KINDS, Fault, PtyEmulator, parse_fault

__all__ = ["FAULT_KINDS", "Fault", "PtyEmulator", "parse_fault"]
