"""Keep the best of several GRU runs by their free run on validation data (``surgkit train pick``)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from surgkit.core.errors import SurgkitError
from surgkit.systems.camera.data import load_episodes
from surgkit.systems.camera.rollouts import free_rollout_mm


def pick_by_free_run(runs: Sequence[str | Path], data: str | Path, out: str | Path, *,
                     force: bool = False) -> dict[str, Any]:
    """Keep the GRU run whose free run over its validation episodes stays closest to the recording.

    Every run is scored by :func:`free_rollout_mm` on the autocamera episodes of the validation split
    stored in its checkpoint (``extra.valid_episodes``), read from ``data``. The runs must share those
    episodes, so the scores compare like with like, and only validation data is looked at: this is
    model selection, as early stopping is. The winner's run directory is copied to ``out`` (a
    temporary folder renamed into place; an existing ``out`` only with ``force``), with ``pick.json``
    beside its checkpoint recording every score. Returns that record.
    """
    import os
    import shutil
    import tempfile

    import torch

    from surgkit.core.fileio import check_output
    from surgkit.models import checkpoint as ckpt

    if not runs:
        raise SurgkitError("no runs to pick from", field="RUNS")
    out = Path(out)
    check_output(out, force)
    srcs = [Path(r) for r in runs]
    if any(s.resolve() == out.resolve() for s in srcs):
        raise SurgkitError("the output folder is one of the runs", path=out, field="--out")
    payloads = [ckpt.load(s, expect_model="gru") for s in srcs]
    valid = None
    for s, p in zip(srcs, payloads):
        ids = (p.get("extra") or {}).get("valid_episodes")
        if not ids:
            raise SurgkitError("checkpoint records no validation episodes", path=ckpt.resolve(s), field="extra.valid_episodes")
        if valid is None:
            valid = list(ids)
        elif list(ids) != valid:
            raise SurgkitError(f"validation episodes differ from {srcs[0]}'s, so the scores would not compare",
                               path=ckpt.resolve(s), field="extra.valid_episodes")
    # the episode ids alone would not catch a file regenerated with other content under the same ids
    # (another --seed, another simulator version): the runs' validation data must be this very file
    try:
        digest = ckpt.file_digest(data)
    except OSError:
        raise SurgkitError("cannot read the data file", path=data, field="--data") from None
    for s, p in zip(srcs, payloads):
        want = (p.get("data") or {}).get("digest")
        if want and not ckpt.digest_matches(data, want):
            raise SurgkitError(f"this file's digest {digest[:16]} is not the {want[:16]} that {s} trained on, so its "
                               "validation episodes are not the ones the run was held out on",
                               path=data, field="data.digest")
    eps = [e for e in load_episodes(data, valid) if e.operator == "autocamera"]
    if not eps:
        raise SurgkitError("the validation split has no autocamera episodes to run free", path=data, field="operator")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scores: dict[str, float] = {}
        n = 0
        for s, p in zip(srcs, payloads):
            _, model = ckpt.build_model(p)
            scores[str(s)], n = free_rollout_mm(model, eps)
    finally:
        torch.set_num_threads(threads)
    best = min(scores, key=lambda k: scores[k])
    record = {"picked": best, "valid_rollout_mm": scores, "episodes": len(eps), "n": n, "data": str(data),
              "rule": "lowest mean free-run distance to the recording (mm) over the validation autocamera episodes"}
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        shutil.copytree(best, tmp, dirs_exist_ok=True)
        (tmp / "pick.json").write_text(json.dumps(record, indent=2) + "\n")
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return record
