"""The ``microalign`` command line and the console: parser, dispatch, commands, output."""
