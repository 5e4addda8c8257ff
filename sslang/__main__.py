"""``python -m sslang`` runs the command line."""

from .cli.main import main

main()
