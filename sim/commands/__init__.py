"""`apugw` subcommands that need the bench ECU: demo, sim, play, evaluate."""
