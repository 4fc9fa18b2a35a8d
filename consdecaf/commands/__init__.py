"""Subcommand modules of the consdecaf CLI; each exposes register(subparsers)."""
