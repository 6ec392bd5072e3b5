"""``python -m surgkit``: the command line."""
from surgkit.cli import main

main()
