"""``python -m dipctl`` runs the command line."""

from dipctl.cli import main

main()
