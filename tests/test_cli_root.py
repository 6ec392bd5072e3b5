import subprocess
import sys

import pytest

from conftest import run_cli

from surgkit import __version__


def test_version_and_help():
    code, out, _ = run_cli("--version")
    assert code == 0 and __version__ in out
    code, out, _ = run_cli("--help")
    assert code == 0
    for group in ("ingest", "data", "synth", "train", "eval", "sim", "bench"):
        assert group in out


def test_help_does_not_import_heavy_libraries():
    # `surgkit --help` must stay fast: torch, mujoco, cv2 and rosbags load lazily inside commands.
    code = ("import sys; from surgkit.cli import app; import typer.testing as t; "
            "r = t.CliRunner().invoke(app, ['--help']); assert r.exit_code == 0, r.output; "
            "heavy = [m for m in ('torch', 'mujoco', 'cv2', 'rosbags', 'matplotlib', 'sklearn') if m in sys.modules]; "
            "print(','.join(heavy))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"heavy modules imported at start-up: {r.stdout.strip()}"


def test_unknown_command_and_metric_exit_2():
    code, _, _ = run_cli("frobnicate")
    assert code == 2
    code, _, err = run_cli("eval", "--metric", "nope", "--checkpoint", "x", "--data", "y")
    assert code == 2 and "unknown metric" in err and "\n" == err[-1] and err.count("\n") == 1


@pytest.mark.parametrize("args,needle", [
    (["train", "gru", "--data", "x.h5", "--out", "OUT", "--start-p", "1.5"], "'--start-p'"),
    (["train", "gru", "--data", "x.h5", "--out", "OUT", "--select-from", "0"], "'--select-from'"),
    (["train", "gru", "--data", "x.h5", "--out", "OUT", "--no-such-flag"], "--no-such-flag"),
    (["train", "gru", "--out", "OUT"], "'--data'"),
    (["no-such-command"], "no-such-command"),
])
def test_usage_errors_are_one_line_with_exit_2_and_write_nothing(tmp_path, args, needle):
    out = tmp_path / "run"
    code, stdout, stderr = run_cli(*[str(out) if a == "OUT" else a for a in args])
    assert code == 2 and stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: surgkit") and needle in lines[0], stderr
    assert not out.exists()
