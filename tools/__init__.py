"""The ``ammr`` command line: one module per subcommand."""
