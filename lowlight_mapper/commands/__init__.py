"""CLI subcommands; each module has ``register(subparsers)`` and imports nothing heavy at module level."""
