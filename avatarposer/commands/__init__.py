"""Command-line layer: one module per ``avatarposer`` subcommand (``configure_parser``, ``run_command``)."""
