"""``make reproduce-drilling``'s report: Table II beside the paper's, the bars, the data digest."""
from __future__ import annotations

import numpy as np

from surgkit.systems.drilling import reproduce as R


def _row(controller, seed, success, time_s=140.0, jerk=6.0, shell="eggshell"):
    return {"controller": controller, "seed": seed, "shell_kind": shell, "n": 60, "success": success,
            "success_ci95": [max(0.0, success - 0.1), min(1.0, success + 0.05)], "time_s": time_s,
            "jerk_score": jerk, "failures": {"breakthrough": 1, "incomplete_window": 2, "time_out": 3}}


def _rows(heco_success, clc_success=0.983):
    rows = {f"eggshell/{c}/seed0": _row(c, 0, s, t, j) for c, s, t, j in
            (("heco", heco_success, 139.0, 5.0), ("vae", 0.0, None, 9.0), ("clc", clc_success, 133.0, 8.7),
             ("expert", 1.0, 143.7, 6.6))}
    rows["finetune/heco_finetuned/seed0"] = _row("heco_finetuned", 0, 0.95, shell="finetune")
    return rows


def test_bars_compare_heco_with_the_baselines_of_the_same_seed():
    b = R._bars(_rows(1.0))
    assert b["seed_0"] == {"heco_success_ge_0.917": True, "heco_above_vae": True, "heco_above_clc": True,
                           "heco_jerk_below_expert": True, "heco_faster_than_expert": True}
    assert b["finetuned_success_ge_0.90"] is True
    tie = R._bars(_rows(0.983))["seed_0"]
    assert tie["heco_above_clc"] is False and tie["heco_success_ge_0.917"] is True  # a tie is not above
    assert R._bars(_rows(0.9))["seed_0"]["heco_success_ge_0.917"] is False


def test_table_prints_every_row_beside_the_paper():
    text = R.table(_rows(1.0)).splitlines()
    assert len(text) == 2 + 5
    heco = next(line for line in text if line.startswith("heco "))
    assert "100.0%" in heco and "139.0" in heco and "91.7 %, 107 s, 4" in heco and "1/2/3" in heco
    vae = next(line for line in text if line.startswith("vae "))
    assert " - " in vae  # no successful run: no completion time


def test_the_data_digest_follows_the_streams_not_the_file(tmp_path):
    import h5py

    from surgkit.models.checkpoint import content_digest

    def write(path, shift, stamp):
        with h5py.File(path, "w") as f:
            f.attrs["created"] = stamp
            g = f.create_group("episodes/demo_000/streams")
            g["action_m"] = np.arange(6.0).reshape(2, 3) + shift
            g["force_n"] = np.arange(2.0) * stamp  # not digested
        return path

    a, b = write(tmp_path / "a.h5", 0.0, 1.0), write(tmp_path / "b.h5", 0.0, 2.0)
    assert content_digest(a, R.DIGESTED) == content_digest(b, R.DIGESTED)
    assert content_digest(write(tmp_path / "c.h5", 1e-9, 1.0), R.DIGESTED) != content_digest(a, R.DIGESTED)


def test_each_sim_waits_for_the_model_it_runs(tmp_path):
    runs = {m: tmp_path / m for m in ("heco", "vae", "heco_finetuned")}
    after = R._sim_jobs(tmp_path, runs, [0, 1], 60)
    got = {k: sorted((j.get("label", j["controller"]), j["shell"], j["seed"]) for j in v) for k, v in after.items()}
    assert got["none"] == [("clc", "eggshell", 0), ("clc", "eggshell", 1), ("expert", "eggshell", 0),
                           ("expert", "eggshell", 1), ("expert", "finetune", 0)]
    assert got["vae"] == [("vae", "eggshell", 0), ("vae", "eggshell", 1), ("video_vae", "eggshell", 0)]
    assert got["heco"] == [("heco", "eggshell", 0), ("heco", "eggshell", 1), ("heco_pretrained", "finetune", 0),
                           ("video_heco", "eggshell", 0)]
    video = next(j for j in after["heco"] if "video" in j)
    assert video["shells"] == 1 and str(video["video"]).endswith(".mp4") and str(video["still"]).endswith(".png")
    assert got["heco_finetuned"] == [("heco_finetuned", "finetune", 0)]
    for v in after.values():
        for j in v:
            assert (j["checkpoint"] is None) == (j["controller"] in ("clc", "expert"))
    assert next(j for j in after["heco_finetuned"])["checkpoint"] == str(runs["heco_finetuned"])


def test_depth_error_is_the_burr_bottom_below_the_inner_surface():
    from surgkit.systems.drilling.config import DrillConfig
    from surgkit.systems.drilling.figures import depth_error

    cfg = DrillConfig()
    r = cfg.window_radius_m
    top = float(cfg.outer_z(r, 0.0))
    t = 0.4e-3
    # burr centre 0.5 mm above the outer surface: its bottom touches the top, 0.4 mm of shell below it
    z = np.array([[r, 0.0, top + cfg.burr_radius_m], [r, 0.0, top - t + cfg.burr_radius_m - 30e-6]])
    np.testing.assert_allclose(depth_error(z, t, cfg), [-t, 30e-6], atol=1e-12)


def test_depth_trace_of_a_file_without_the_stream_is_one_line(tmp_path):
    import h5py
    import pytest

    from surgkit.core.errors import SurgkitError
    from surgkit.systems.drilling.figures import read_trace

    from test_drilling_models import _demo_file

    demo = _demo_file(tmp_path / "d.h5", n_eps=1, n=12)
    with pytest.raises(SurgkitError, match="no episode 'nope'"):
        read_trace(demo, "nope")
    with pytest.raises(SurgkitError, match="shell_thickness_m"):
        read_trace(demo, "demo_000")
    with h5py.File(demo, "a") as f:
        f["episodes/demo_000"].attrs["shell_thickness_m"] = 0.39e-3
    tr = read_trace(demo, "demo_000")
    assert len(tr["t_s"]) == len(tr["error_m"]) == 12 * 10
