"""One module per ``tvhil`` subcommand, each with ``register(parser)`` setting ``func``."""
