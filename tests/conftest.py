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


def assert_ticks_equal_the_whole_trial(m, f, eid: str, n: int) -> None:
    """A causal sequence model stepped tick by tick from raw stream values (as live) gives its
    whole-trial probabilities on the first ``n`` frames of ``eid``."""
    import numpy as np

    from surgkit.systems.gestures import features as G
    from surgkit.systems.gestures import seqonline as SO

    whole = SO.run_trial(m, f, eid)
    runner, window = SO.TickRunner(m), G.OnlineWindow(m.spec)
    arrays = {k: f.stream(eid, k) for k in f.stream_names(eid)}
    ticks = np.stack([runner.step(window._row({k: a[t] for k, a in arrays.items()})) for t in range(n)])
    np.testing.assert_allclose(ticks, whole[:n], atol=1e-4)
