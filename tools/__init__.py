"""Command-line tools ``lt-<task>``: one module per command, each a thin face over :mod:`toolkit`."""
