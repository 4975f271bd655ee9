"""The run record on disk: its layout, writing it, reading it back, listing, showing, repairing
and pruning records."""
