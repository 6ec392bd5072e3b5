"""Running a ``surgkit`` command in a child process, for the reproduction scripts."""
from __future__ import annotations

import subprocess
import sys


def run_surgkit(*args: str, say=None) -> None:
    """Run ``surgkit ARGS...`` with this interpreter (``python -m surgkit``) in the current folder.

    A child process keeps each step's memory and threads its own, as the Makefile's steps are;
    a non-zero exit raises :class:`subprocess.CalledProcessError`.
    """
    if say is not None:
        say("$ surgkit " + " ".join(args))
    subprocess.run([sys.executable, "-m", "surgkit", *args], check=True)
