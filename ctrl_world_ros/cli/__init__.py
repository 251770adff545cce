"""The ``ctrl-world`` command line: one module per command group."""
