"""Command-line entry points, one module per subcommand (see t2s.cli)."""
