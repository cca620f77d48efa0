"""The ``stereomamba`` command line: one module per subcommand."""
