"""`apugw` subcommands of the gateway (entry points in pyproject.toml)."""
