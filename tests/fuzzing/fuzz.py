"""Fuzz every reader through the real CLI: ``PYTHONPATH=tests python -m fuzzing.fuzz`` (``make fuzz``).

Each input is built by a hypothesis strategy (:mod:`fuzzing.fuzz_inputs`,
:mod:`fuzzing.fuzz_media`) in a fresh folder, then read by the ``surgkit`` command that
reads it, run in-process (``run_cli``) with stdout and stderr captured at the file-descriptor
level, so a C library's message counts too.  Each input gets one outcome:

* ``ok``: exit 0, every stderr line a ``warning:``/``note:``, and the output (if any) opens;
* ``error``: exit 2 and stderr holds exactly one ``error:`` line (warnings may precede it);
* ``invalid``: ``data validate`` only: exit 1 with its report and one ``error:`` line;

and these are failures:

* ``crash``: an exception out of ``run_cli``, another exit code, or other stderr;
* ``timeout``: the command ran past :data:`TIMEOUT_S` seconds (a hang inside C code, where
  the alarm cannot interrupt it, ends the whole run after three times that, with a traceback);
* ``leftover``: the folder holds something other than the inputs and, after ``ok``, the one
  output (a ``.tmp``, a lock, a partial output), or a temporary file was left in ``TMPDIR``;
* ``modified``: an input (the file ``ingest video --into`` edits, on an error) changed.

The counts are of inputs actually run (counted inside the test body): hypothesis runs are
repeated with the next seed until each reader reaches ``--examples``.
"""
from __future__ import annotations

import argparse
import contextlib
import faulthandler
import functools
import hashlib
import io
import os
import shutil
import signal
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Callable

from fuzzing import fuzz_inputs as FI
from fuzzing import fuzz_media as FM
from surgkit.data.h5io import LAYOUT_ERROR

TIMEOUT_S = 20.0
FAILURES = ("crash", "timeout", "leftover", "modified", "died")
READERS: dict[str, Callable] = {
    "grace": FI.grace, "jigsaws": FI.jigsaws, "csv-map": FI.csv_map, "dvrk-csv": FI.dvrk_csv, "bag": FI.bag,
    "images": FM.images, "coco": FM.coco, "voc": FM.voc, "keypoints-csv": FM.keypoints, "video": FM.video,
    "surgkit-h5": FM.h5,
}


_FATAL = None  # the stream faulthandler writes to (kept open for the life of the run)


class FuzzTimeout(BaseException):
    """Raised by the alarm; a BaseException so that no reader's ``except Exception`` swallows it."""


def _alarm(signum, frame):
    raise FuzzTimeout()


@contextlib.contextmanager
def _captured():
    """Capture fd 1 and fd 2 (and sys.stdout/stderr) into files; yields a dict filled on exit."""
    res: dict[str, str] = {}
    saved = [os.dup(1), os.dup(2)]
    files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
    py_out, py_err = io.StringIO(), io.StringIO()
    sys.stdout.flush(), sys.stderr.flush()
    os.dup2(files[0].fileno(), 1)
    os.dup2(files[1].fileno(), 2)
    try:
        with contextlib.redirect_stdout(py_out), contextlib.redirect_stderr(py_err):
            yield res
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        for k, f, py in (("stdout", files[0], py_out), ("stderr", files[1], py_err)):
            f.seek(0)
            res[k] = py.getvalue() + f.read().decode(errors="replace")
            f.close()


def _tree(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every file under ``root`` (folders as "dir")."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "dir" if p.is_dir() and not p.is_symlink() else hashlib.sha256(p.read_bytes()).hexdigest() \
            if p.is_file() else "other"
    return out


def _opens(path: Path) -> str | None:
    from surgkit.data.format import open_file

    try:
        f = open_file(path)
        ids = f.episode_ids()
        if not ids:
            return "output holds no episode"
    except Exception as e:  # the output of a successful ingest must open
        return f"output does not open: {e.__class__.__name__}: {e}"
    return None


class _Built:
    """``surgkit.cli.app`` with its click command built once: typer rebuilds the whole command tree
    on every call (0.4 s here), which would dominate a run; ``run_cli`` calls it the same way."""

    def __init__(self) -> None:
        import typer

        from surgkit.cli import app

        self.command = typer.main.get_command(app)

    def __call__(self, *args, **kwargs):
        return self.command(*args, **kwargs)


@functools.lru_cache(maxsize=1)
def cli_app() -> _Built:
    return _Built()


def run_case(case: FI.Case, d: Path, tmp: Path, timeout_s: float = TIMEOUT_S) -> tuple[str, str]:
    """Run one case's command through ``run_cli``; return (outcome, detail)."""
    from surgkit.cli._common import run_cli

    app = cli_app()

    before = _tree(d)
    code: object = None
    detail = ""
    old_tmp, tempfile.tempdir = tempfile.tempdir, str(tmp)
    old = signal.signal(signal.SIGALRM, _alarm)
    t0 = time.monotonic()
    # the alarm needs Python code to run; a hang inside C code ends the process instead, loudly (with
    # --jobs, the reader's child: its row then reports "died" with this traceback and the input)
    faulthandler.dump_traceback_later(3 * timeout_s + 10, exit=True, file=_FATAL or sys.__stderr__)
    with _captured() as cap:
        try:
            signal.setitimer(signal.ITIMER_REAL, timeout_s)
            try:
                run_cli(app, case.argv)
                code = 0
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
        except SystemExit as e:
            code = 0 if e.code is None else e.code
        except FuzzTimeout:
            code = "timeout"
        except BaseException:
            code = "exception"
            detail = traceback.format_exc()
        finally:
            faulthandler.cancel_dump_traceback_later()
            signal.signal(signal.SIGALRM, old)
            tempfile.tempdir = old_tmp
    dt = time.monotonic() - t0
    err = cap["stderr"]
    lines = [x for x in err.splitlines() if x.strip()]
    if code == "timeout":
        return "timeout", f"ran past {timeout_s:g} s"
    if code == "exception":
        return "crash", detail
    after = _tree(d)
    leftover_tmp = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*"))
    if leftover_tmp:
        return "leftover", f"left in TMPDIR: {leftover_tmp[:5]}"
    outputs = set()
    if code == 0:
        for o in (case.out, case.out_dir):
            if o is not None:
                outputs.add(str(o.relative_to(d)))
        if case.out_dir is not None:
            outputs |= {k for k in after if k.startswith(str(case.out_dir.relative_to(d)) + os.sep)}
    extra = sorted(set(after) - set(before) - outputs)
    if extra:
        return "leftover", f"exit {code}: left {extra[:5]}"
    changed = sorted(k for k in before if after.get(k) != before[k]
                     and not (code == 0 and case.edits is not None and k == str(case.edits.relative_to(d))))
    if changed:
        return "modified", f"exit {code}: changed or removed {changed[:5]}"
    warn = [x for x in lines if x.startswith(("warning:", "note:"))]
    others = [x for x in lines if x not in warn]
    if code == 0:
        if others:
            return "crash", f"exit 0 with stderr: {err[-2000:]}"
        if case.out is not None:
            bad = _opens(case.out) if case.out.exists() else "exit 0 but no output"
            if bad:
                return "crash", bad
        return "ok", f"{dt:.2f} s"
    if code in (1, 2) and len(others) == 1 and others[0].startswith("error:") and \
            (code == 2 or case.argv[:2] == ["data", "validate"]):
        return ("error" if code == 2 else "invalid"), others[0][:300]
    return "crash", f"exit {code} with stderr: {err[-2000:]}"


def fuzz_reader(name: str, examples: int, seed: int = 0, *, timeout_s: float = TIMEOUT_S, derandomize: bool = False,
                keep: Path | None = None, max_kept: int = 5, last: Path | None = None) -> dict:
    """Run ``examples`` generated inputs through reader ``name``; return its counts and the first failures.

    ``last``, if given, holds the command line of the input being run (for a process that dies)."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    build = READERS[name]
    counts: Counter = Counter()
    build_errors: list[str] = []
    net = [0]  # errors raised by the layout net (h5io.layout_errors) rather than a named check
    failures: list[dict] = []
    # a RAM disk where there is one: every ingest fsyncs its output, which a disk makes slow
    shm = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    base = Path(tempfile.mkdtemp(prefix=f"surgkit-fuzz-{name}-", dir=shm))
    runs = 0
    try:
        while sum(counts.values()) < examples:
            left = examples - sum(counts.values())

            @settings(max_examples=left, database=None, deadline=None, derandomize=derandomize,
                      phases=[Phase.generate], suppress_health_check=list(HealthCheck), print_blob=False)
            @given(st.data())
            def body(data):
                k = sum(counts.values())
                d, tmp = base / f"in{k}", base / f"tmp{k}"
                d.mkdir()
                tmp.mkdir()
                try:
                    try:
                        case = build(data, d)
                    except Exception:  # the generator's own failure is not an input: counted apart
                        build_errors.append(traceback.format_exc()[-1500:])
                        return
                    if last is not None:  # what was running, should the process die inside C code
                        last.write_text(" ".join(case.argv) + "\n")
                    outcome, detail = run_case(case, d, tmp, timeout_s)
                    counts[outcome] += 1
                    if outcome == "error" and LAYOUT_ERROR in detail:
                        net[0] += 1
                    if outcome in FAILURES:
                        rec = {"outcome": outcome, "argv": [a.replace(str(d), "IN") for a in case.argv],
                               "detail": detail[-3000:]}
                        if keep is not None and len(failures) < max_kept:
                            dest = keep / name / f"{len(failures)}"
                            shutil.rmtree(dest, ignore_errors=True)
                            shutil.copytree(d, dest, symlinks=True)
                            rec["kept"] = str(dest)
                        if len(failures) < max_kept:
                            failures.append(rec)
                finally:
                    shutil.rmtree(d, ignore_errors=True)
                    shutil.rmtree(tmp, ignore_errors=True)

            if not derandomize:
                body = hseed(seed + runs)(body)
            before = sum(counts.values())
            body()
            runs += 1
            if sum(counts.values()) == before:
                break  # hypothesis generated nothing more: report what ran
            if derandomize:
                break
    finally:
        shutil.rmtree(base, ignore_errors=True)
    total = sum(counts.values())
    return {"inputs": total, "outcomes": dict(sorted(counts.items())), "failures": sum(counts[f] for f in FAILURES),
            "errors_from_layout_net": net[0], "inputs_not_built": len(build_errors),
            "first_build_errors": build_errors[:3],
            "first_failures": failures, "hypothesis_runs": runs}


def markdown_table(report: dict) -> str:
    """The per-reader counts of a ``--json-out`` report as a Markdown table (docs/SAFETY.md)."""
    cols = ["ok", "error", "invalid", *FAILURES]
    lines = ["| Reader | Inputs | " + " | ".join(cols) + " | layout net | inputs/s |",
             "|---" * (len(cols) + 4) + "|"]
    for name, r in report["readers"].items():
        o = r["outcomes"]
        lines.append(f"| {name} | {r['inputs']:,} | " + " | ".join(f"{o.get(c, 0):,}" for c in cols)
                     + f" | {r.get('errors_from_layout_net', 0):,} | {r.get('inputs_per_s', 0):g} |")
    return "\n".join(lines)


def _timed(name: str, a: argparse.Namespace) -> dict:
    t0 = time.monotonic()
    last = None if a.json_out is None else a.json_out.parent / f"{a.json_out.stem}.d" / f"{name}.last"
    if last is not None:
        last.parent.mkdir(parents=True, exist_ok=True)
    r = fuzz_reader(name, a.examples, a.seed, timeout_s=a.timeout, keep=a.keep, last=last)
    if last is not None:
        last.unlink(missing_ok=True)
    r["seconds"] = round(time.monotonic() - t0, 1)
    r["inputs_per_s"] = round(r["inputs"] / max(r["seconds"], 1e-9), 1)
    if a.json_out is not None:  # each reader's counts as soon as it is done, whatever happens to the others
        from surgkit.core.jsonio import write_json

        write_json({name: r}, a.json_out.parent / f"{a.json_out.stem}.d" / f"{name}.json", force=True)
    return r


def _children(names: list[str], a: argparse.Namespace, argv: list[str]) -> list[dict]:
    """Each reader in its own ``python -m fuzzing.fuzz --readers NAME`` child, ``a.jobs`` at a time.

    A child of its own (not a fork pool) so that a process killed inside C code (a signal, the
    memory limit) costs that reader alone, and is reported as a failure with its last input."""
    import json
    import subprocess

    if a.json_out is None:
        raise SystemExit("error: --jobs above 1 needs --json-out (the children report through it)")
    part = a.json_out.parent / f"{a.json_out.stem}.d"
    part.mkdir(parents=True, exist_ok=True)
    cleaned, skip = [], False
    for x in argv:
        if skip:
            skip = False
            continue
        if x in ("--jobs", "--readers", "--json-out"):
            skip = True
            continue
        if x.startswith(("--jobs=", "--readers=", "--json-out=")):
            continue
        cleaned.append(x)
    order = sorted(names, key=lambda n: n != "bag")  # the slowest first, so it does not run alone at the end
    running: dict[str, tuple[subprocess.Popen, object]] = {}
    done: dict[str, dict] = {}
    while order or running:
        while order and len(running) < a.jobs:
            n = order.pop(0)
            (part / f"{n}.json").unlink(missing_ok=True)
            log = open(part / f"{n}.log", "wb")
            cmd = [sys.executable, "-m", "fuzzing.fuzz", *cleaned, "--readers", n, "--jobs", "1",
                   "--json-out", str(part / f"{n}.json")]
            running[n] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), log)
        time.sleep(1.0)
        for n, (proc, log) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[n]
            got = part / f"{n}.json"
            if got.exists():
                done[n] = json.loads(got.read_text())["readers"][n]
                continue
            lastf = part / f"{n}.d" / f"{n}.last"
            text = (part / f"{n}.log").read_text(errors="replace")
            # a signal ("Fatal Python error") or a hang in C code (faulthandler's "Timeout (...)!")
            at = max(text.find("Fatal Python error"), text.find("Timeout ("))
            tail = text[at:at + 3000] if at >= 0 else text[-3000:]
            done[n] = {"inputs": 0, "outcomes": {"died": 1}, "failures": 1, "errors_from_layout_net": 0,
                       "inputs_not_built": 0, "first_build_errors": [], "hypothesis_runs": 0,
                       "first_failures": [{"outcome": "died", "argv": (lastf.read_text().split()
                                           if lastf.exists() else []),
                                           "detail": f"the reader's process exited {proc.returncode}: {tail}"}],
                       "seconds": 0.0, "inputs_per_s": 0.0}
    return [done[n] for n in names]


def main(argv: list[str] | None = None) -> int:
    import hypothesis

    from surgkit.core.jsonio import write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--examples", type=int, default=10_000, help="generated inputs per reader (default 10000)")
    ap.add_argument("--readers", default=",".join(READERS), help=f"comma-separated subset of {list(READERS)}")
    ap.add_argument("--seed", type=int, default=0, help="hypothesis seed of the first run (later runs: +1, +2 ...)")
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S, help="seconds per input before it counts as a hang")
    ap.add_argument("--json-out", type=Path, default=None, help="write the counts here")
    ap.add_argument("--max-memory-gib", type=int, default=8, help="address-space limit of the run (GiB)")
    ap.add_argument("--jobs", type=int, default=1, help="readers fuzzed side by side, one process each")
    ap.add_argument("--keep", type=Path, default=None, help="copy the first failing inputs of each reader here")
    ap.add_argument("--table", type=Path, default=None, help="print the Markdown table of this report and exit")
    a = ap.parse_args(argv)
    if a.table is not None:
        import json

        print(markdown_table(json.loads(a.table.read_text())))
        return 0
    names = [n.strip() for n in a.readers.split(",") if n.strip()]
    unknown = [n for n in names if n not in READERS]
    if unknown:
        print(f"error: unknown reader {unknown[0]!r}; known: {list(READERS)}", file=sys.stderr)
        return 2
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    # a signal inside C code leaves its Python traceback, on a copy of fd 2 (each input captures fd 2)
    global _FATAL
    _FATAL = os.fdopen(os.dup(2), "w")
    faulthandler.enable(file=_FATAL)
    import resource

    # a safety net for the machine: an input that makes a reader allocate without bound fails
    # with MemoryError (counted as a crash) instead of waking the OOM killer
    resource.setrlimit(resource.RLIMIT_AS, (a.max_memory_gib << 30, resource.getrlimit(resource.RLIMIT_AS)[1]))
    report = {"examples_per_reader": a.examples, "timeout_s": a.timeout, "seed": a.seed,
              "hypothesis_version": hypothesis.__version__, "outcome_rule": "ok | error (exit 2, one error: line) | "
              "invalid (data validate: exit 1, report, one error: line); failures: " + ", ".join(FAILURES),
              "readers": {}}
    report["jobs"] = a.jobs
    if a.jobs > 1:
        results = iter(_children(names, a, argv if argv is not None else sys.argv[1:]))
    else:
        results = (_timed(n, a) for n in names)
    for name, r in zip(names, results):
        report["readers"][name] = r
        print(f"{name}: {r['inputs']} inputs, {r['outcomes']}, {r['seconds']} s", flush=True)
        for f in r["first_failures"]:
            print(f"  {f['outcome']}: {' '.join(f['argv'])}\n    {f['detail'][-600:]}", flush=True)
        if a.json_out is not None:
            write_json(report, a.json_out, force=True)
    bad = sum(r["failures"] for r in report["readers"].values())
    short = [n for n, r in report["readers"].items() if r["inputs"] < a.examples]
    print(f"total: {sum(r['inputs'] for r in report['readers'].values())} inputs, {bad} failures"
          + (f"; fewer than {a.examples} inputs for {short}" if short else ""))
    return 1 if bad or short else 0


if __name__ == "__main__":
    sys.exit(main())
