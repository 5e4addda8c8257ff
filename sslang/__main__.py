"""``python -m sslang`` runs the command line."""

from .cli import main

main()
