import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

REPO = Path(__file__).resolve().parents[1]
REALDATA = REPO.parent / "shared" / "realdata"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Path to ../shared/realdata; tests using it skip when it is absent."""
    if not REALDATA.exists():
        pytest.skip("../shared/realdata is not present")
    return REALDATA


def run_cli(*args: str):
    """Run the surgkit CLI in-process; return (exit_code, stdout, stderr)."""
    import contextlib
    import io

    from surgkit.cli import main

    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
        except SystemExit as e:
            code = int(e.code or 0)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="session")
def suturing_h5(tmp_path_factory) -> Path:
    """A tiny synthetic GRACE-style suturing file (3 users, 1 trial each, seed 1), made by the CLI."""
    p = tmp_path_factory.mktemp("syn") / "syn.h5"
    code, out, err = run_cli("synth", "suturing", "-o", p, "--users", "3", "--trials", "1", "--stitches", "3",
                             "--seed", "1")
    assert code == 0, err
    return p
