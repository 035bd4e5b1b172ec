"""The `insight` command line: one module per command group."""
