"""eval --metric pd: P^PD=n (seed 002 eq. 3) on a hand-worked case, in px and through depth and K in mm,
and bad keypoint predictions files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.format import write_file
from surgkit.metrics import keypoints

H, W = 48, 64
NAMES = ["ctm", "chin"]
GT = np.array([[[10, 10], [30, 20]], [[10, 10], [5, 5]], [[20, 10], [0, 0]], [[10, 10], [0, 0]], [[40, 30], [0, 0]]],
              np.float32)
VIS = np.array([[2, 2], [2, 0], [1, 0], [2, 0], [2, 0]], np.int8)  # 6 labelled keypoints (one occluded)
# ctm errors 3, 7, 12, 25 px and one missing (image 4); chin error exactly 5 px (3-4-5) on image 0
PRED_ROWS = [(0, "ctm", 13, 10), (1, "0", 17, 10), (2, "ctm", 20, 22), (3, "ctm", 25, 30),
             (0, "chin", 33, 24), (1, "1", 60, 40)]  # the last one is on an unlabelled keypoint: ignored
# hand-worked: errors [3, 7, 12, 25, missing, 5] over n = 6 labelled keypoints
PD_PX = {"5": 1 / 6, "10": 3 / 6, "20": 4 / 6, "30": 5 / 6}
# depth 0.03 m everywhere and fx = fy = 100 px: 1 px of error at constant depth = 0.3 mm
Z_M, F_PX = 0.03, 100.0


def make_file(path: Path, depth: bool = False) -> Path:
    im = ImageStream(rgb=np.zeros((len(GT), H, W, 3), np.uint8), files=[f"f{i}.png" for i in range(len(GT))])
    if depth:
        d = np.full((len(GT), H, W), Z_M, np.float32)
        d[2, 22, 20] = 0.0  # no depth under image 2's prediction: a miss in mm
        d[4, 30, 40] = 0.0  # no depth under image 4's label: not scored in mm
        im.depth_m = d
    ann = Annotations(camera="main", keypoints_px=GT, keypoints_visible=VIS, keypoint_names=list(NAMES))
    write_file(path, [Episode(id="kp", time_s=np.arange(len(GT), dtype=float), images={"main": im},
                              annotations=ann)], "test", force=True)
    if depth:
        import h5py

        from surgkit.data.camera_model import CameraGeometry, write_geometry

        with h5py.File(path, "r+") as h5:
            geom = CameraGeometry(width_px=W, height_px=H, K=[[F_PX, 0, W / 2], [0, F_PX, H / 2], [0, 0, 1]],
                                  source="test")
            write_geometry(h5["episodes/kp/images/main"], geom)
    return path


def write_csv(path: Path, rows=PRED_ROWS, header="image_id,keypoint,x,y") -> Path:
    path.write_text(header + "\n" + "".join(f"{i},{k},{x},{y}\n" for i, k, x, y in rows))
    return path


def test_pd_scores_hand_worked():
    pred = np.full(GT.shape, np.nan)
    index = {n: j for j, n in enumerate(NAMES)}
    for i, k, x, y in PRED_ROWS:
        pred[i, index.get(k, int(k) if k.isdigit() else -1)] = (x, y)
    r = keypoints.pd_scores(GT, VIS, pred, names=NAMES)
    assert r["n"] == 6 and r["n_missing"] == 1
    assert r["pd_px"] == pytest.approx(PD_PX)
    assert r["mean_px"] == pytest.approx((3 + 7 + 12 + 25 + 5) / 5)
    ctm, chin = r["per_keypoint"]
    assert ctm["keypoint"] == "ctm" and ctm["n"] == 5 and ctm["pd_px"] == pytest.approx(
        {"5": 1 / 5, "10": 2 / 5, "20": 3 / 5, "30": 4 / 5})
    # exactly 5 px is not strictly below 5
    assert chin["n"] == 1 and chin["pd_px"] == {"5": 0.0, "10": 1.0, "20": 1.0, "30": 1.0}
    assert sorted(r["errors_px"]) == pytest.approx([3, 5, 7, 12, 25])


def test_eval_pd_cli(tmp_path):
    data = make_file(tmp_path / "kp.h5")
    preds = write_csv(tmp_path / "p.csv")
    js = tmp_path / "r.json"
    code, _, err = run_cli("eval", "--metric", "pd", "--predictions", preds, "--data", data, "--json-out", js)
    assert code == 0, err
    r = json.loads(js.read_text())
    assert r["n"] == 6 and r["n_missing"] == 1 and r["pd_px"] == pytest.approx(PD_PX)
    assert "pd_mm" not in r  # no depth or K in this file
    assert [row["keypoint"] for row in r["per_keypoint"]] == NAMES
    assert (tmp_path / "r_hist.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # any list of thresholds; --fail-under on a dotted key
    code, out, err = run_cli("eval", "--metric", "pd", "--predictions", preds, "--data", data, "--pd-px", "7,12.5",
                             "--fail-under", "pd_px.7=0.3")
    assert code == 0, err
    assert json.loads(out)["pd_px"] == pytest.approx({"7": 2 / 6, "12.5": 4 / 6})
    code, _, err = run_cli("eval", "--metric", "pd", "--predictions", preds, "--data", data,
                           "--fail-under", "pd_px.10=0.6")
    assert code == 1 and "pd_px.10=0.5" in err
    # the same predictions as JSON
    pj = tmp_path / "p.json"
    pj.write_text(json.dumps([{"image_id": i, "keypoint": k, "x": x, "y": y} for i, k, x, y in PRED_ROWS]))
    code, out, err = run_cli("eval", "--metric", "pd", "--predictions", pj, "--data", data)
    assert code == 0, err
    assert json.loads(out)["pd_px"] == pytest.approx(PD_PX)


def test_eval_pd_mm_through_depth_and_k(tmp_path):
    data = make_file(tmp_path / "kp.h5", depth=True)
    code, out, err = run_cli("eval", "--metric", "pd", "--predictions", write_csv(tmp_path / "p.csv"), "--data", data)
    assert code == 0, err
    r = json.loads(out)
    assert r["pd_px"] == pytest.approx(PD_PX)
    # mm errors: 0.9, 2.1, miss (no depth under the prediction), 7.5, 1.5; image 4's label has no depth
    assert r["mm"]["n"] == 5 and r["mm"]["n_missing"] == 1
    assert r["pd_mm"] == pytest.approx({"1": 1 / 5, "2": 2 / 5, "5": 3 / 5})
    assert r["mm"]["mean_mm"] == pytest.approx((0.9 + 2.1 + 7.5 + 1.5) / 4, abs=1e-4)


def _one_error_line(args, *must):
    code, out, err = run_cli(*args)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    for m in must:
        assert m in lines[0], (m, lines[0])


@pytest.mark.parametrize("header, rows, words", [
    ("image_id,keypoint,x", [(0, "ctm", 1, "")], ["y", "missing column"]),
    ("image_id,keypoint,x,y", [(0, "ctm", 1, 2), (5, "ctm", 1, 2)], ["row 2", "image_id", "unknown image_id 5"]),
    ("image_id,keypoint,x,y", [(0, "nose", 1, 2)], ["row 1", "keypoint", "unknown keypoint 'nose'"]),
    ("image_id,keypoint,x,y", [(0, "2", 1, 2)], ["row 1", "keypoint", "unknown keypoint '2'"]),
    ("image_id,keypoint,x,y", [(0, "ctm", "nan", 2)], ["row 1", "x", "finite number"]),
    ("image_id,keypoint,x,y", [(0, "ctm", 1, 2), (0, "0", 3, 4)], ["row 2", "a second prediction"]),
])
def test_bad_keypoint_predictions(tmp_path, header, rows, words):
    data = make_file(tmp_path / "kp.h5")
    p = write_csv(tmp_path / "bad.csv", rows, header)
    _one_error_line(["eval", "--metric", "pd", "--predictions", p, "--data", data], "bad.csv", *words)


def test_bad_pd_options(tmp_path):
    data = make_file(tmp_path / "kp.h5")
    p = write_csv(tmp_path / "p.csv")
    _one_error_line(["eval", "--metric", "pd", "--predictions", p, "--data", data, "--pd-px", "5,-1"], "--pd-px")
    _one_error_line(["eval", "--metric", "pd", "--predictions", tmp_path / "nope.csv", "--data", data],
                    "nope.csv", "not found")
    pj = tmp_path / "p.json"
    pj.write_text(json.dumps([{"image_id": 0, "keypoint": "ctm", "x": 1}]))
    _one_error_line(["eval", "--metric", "pd", "--predictions", pj, "--data", data], "p.json", "[0].y")
