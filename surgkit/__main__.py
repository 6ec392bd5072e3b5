"""``python -m surgkit``: the command line; ``torchrun ... -m surgkit train ...`` runs it once per rank.

Under ``torchrun`` every rank runs the same command, and rank 0 alone reports: the others' standard
output (the run summary, the same on every rank) is dropped; their errors still reach stderr.
"""
import os
import sys

from surgkit.cli import main

if os.environ.get("RANK", "0") not in ("", "0"):
    sys.stdout = open(os.devnull, "w")

main()
