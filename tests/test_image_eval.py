"""eval --metric map and data export-coco: pycocotools' own COCOeval, a hand-worked confusion matrix,
the export schema, --fail-under / --json-out, bad predictions files, and the real raccoon folder."""
from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.episode import Annotations, Episode, ImageStream
from surgkit.data.format import write_file
from surgkit.metrics import detection

CLASSES = ["tool", "needle"]
SIZES = [(48, 64), (40, 50), (48, 64), (30, 40)]  # (h, w) of images 0..3
# (image, class, x0, y0, x1, y1) px
BOXES = [(0, 0, 10, 10, 30, 30), (0, 1, 40, 5, 60, 25), (1, 0, 0, 0, 20, 20), (3, 0, 5, 5, 25, 25)]
# COCO results, category_id = class + 1; image 2 has no box, image 3 no prediction
DETS = [
    {"image_id": 0, "category_id": 1, "bbox": [10, 10, 20, 20], "score": 0.95},  # exact on box 0
    {"image_id": 0, "category_id": 2, "bbox": [44, 5, 20, 20], "score": 0.80},   # box 1 shifted: IoU 2/3
    {"image_id": 0, "category_id": 1, "bbox": [40, 30, 20, 15], "score": 0.92},  # false positive
    {"image_id": 1, "category_id": 1, "bbox": [3, 3, 20, 20], "score": 0.60},    # box 2: IoU 289/511
    {"image_id": 1, "category_id": 2, "bbox": [1, 1, 20, 20], "score": 0.91},    # box 2, wrong class: IoU .82
    {"image_id": 2, "category_id": 1, "bbox": [5, 5, 10, 10], "score": 0.97},    # false positive, no box there
]


def make_file(path: Path, boxes=BOXES, eid: str = "images", extra: list[Episode] | None = None) -> Path:
    h = max(s[0] for s in SIZES)
    w = max(s[1] for s in SIZES)
    b = np.array([x[2:] for x in boxes], np.float32).reshape(-1, 4)
    ann = Annotations(camera="main", boxes_xyxy_px=b, boxes_frame=np.array([x[0] for x in boxes]),
                      boxes_class=np.array([x[1] for x in boxes]), class_names=list(CLASSES))
    ep = Episode(id=eid, time_s=np.arange(len(SIZES), dtype=float),
                 images={"main": ImageStream(rgb=np.zeros((len(SIZES), h, w, 3), np.uint8),
                                             size_hw=np.array(SIZES), files=[f"im{i}.png" for i in range(len(SIZES))])},
                 annotations=ann)
    write_file(path, [ep, *(extra or [])], "test", force=True)
    return path


def export(tmp_path: Path, data: Path, *extra: str) -> dict:
    out = tmp_path / "gt.json"
    code, _, err = run_cli("data", "export-coco", data, "-o", out, "--force", *extra)
    assert code == 0, err
    return json.loads(out.read_text())


def cocoeval_direct(gt_path: Path, dets_path: Path, cat_ids=None) -> np.ndarray:
    """pycocotools run as its own documentation shows, from the two JSON files."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gt = COCO(str(gt_path))
    dt = gt.loadRes(str(dets_path))
    ev = COCOeval(gt, dt, "bbox")
    if cat_ids is not None:
        ev.params.catIds = list(cat_ids)
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    return ev.stats


def test_export_coco_schema(tmp_path):
    data = make_file(tmp_path / "d.h5")
    doc = export(tmp_path, data)
    assert set(doc) >= {"images", "annotations", "categories"}
    assert doc["images"] == [{"id": i, "file_name": f"im{i}.png", "width": w, "height": h}
                             for i, (h, w) in enumerate(SIZES)]
    assert doc["categories"] == [{"id": 1, "name": "tool"}, {"id": 2, "name": "needle"}]
    assert len(doc["annotations"]) == len(BOXES)
    for k, (a, (img, cls, x0, y0, x1, y1)) in enumerate(zip(doc["annotations"], BOXES)):
        assert set(a) == {"id", "image_id", "category_id", "bbox", "area", "iscrowd"}
        assert a["id"] == k + 1 and a["image_id"] == img and a["category_id"] == cls + 1 and a["iscrowd"] == 0
        assert a["bbox"] == [x0, y0, x1 - x0, y1 - y0] and a["area"] == (x1 - x0) * (y1 - y0)


def test_export_coco_needs_episode_when_several(tmp_path):
    other = Episode(id="more", time_s=np.arange(1.0),
                    images={"main": ImageStream(rgb=np.zeros((1, 8, 8, 3), np.uint8))},
                    annotations=Annotations(camera="main", boxes_xyxy_px=np.array([[1, 1, 4, 4]], np.float32),
                                            boxes_frame=np.array([0]), boxes_class=np.array([0]), class_names=["x"]))
    data = make_file(tmp_path / "two.h5", extra=[other])
    out = tmp_path / "gt.json"
    code, _, err = run_cli("data", "export-coco", data, "-o", out)
    assert code == 2 and "--episode" in err and "2 image episodes" in err and not out.exists()
    doc = export(tmp_path, data, "--episode", "more")
    assert doc["categories"] == [{"id": 1, "name": "x"}] and doc["annotations"][0]["bbox"] == [1, 1, 3, 3]
    assert doc["images"][0]["file_name"] == "000000.png"  # no source names stored
    assert run_cli("data", "export-coco", data, "-o", out, "--episode", "more")[0] == 2  # exists, no --force


def test_map_matches_cocoeval_on_hand_made_case(tmp_path):
    data = make_file(tmp_path / "d.h5")
    gt = export(tmp_path, data)
    dets_path = tmp_path / "dets.json"
    dets_path.write_text(json.dumps(DETS))
    stats = cocoeval_direct(tmp_path / "gt.json", dets_path)
    got = detection.coco_map(gt, copy.deepcopy(DETS))
    assert 0.1 < stats[0] < 0.9  # a case that is neither perfect nor empty
    assert got["map"] == pytest.approx(stats[0], abs=1e-12) and got["map50"] == pytest.approx(stats[1], abs=1e-12)
    for cid, name in ((1, "tool"), (2, "needle")):
        one = cocoeval_direct(tmp_path / "gt.json", dets_path, cat_ids=[cid])
        assert got["per_class_ap"][name] == pytest.approx(one[0], abs=1e-12)
        assert got["per_class_ap50"][name] == pytest.approx(one[1], abs=1e-12)
    # the CLI gives the same numbers
    js = tmp_path / "r.json"
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", dets_path, "--data", data, "--json-out", js)
    assert code == 0, err
    r = json.loads(js.read_text())
    assert r["map"] == pytest.approx(stats[0], abs=1e-12) and r["map50"] == pytest.approx(stats[1], abs=1e-12)
    assert r["n_images"] == r["n"] == 4 and r["n_gt"] == 4 and r["n_dets"] == 6
    assert (tmp_path / "r_pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_confusion_hand_worked(tmp_path):
    gt = export(tmp_path, make_file(tmp_path / "d.h5"))
    # at 0.9: box 0 found as tool; two tool false positives; needle det on box 2 (a tool);
    # box 1 (needle, its det scores 0.8) and box 3 (no det) missed
    c = detection.confusion(gt, DETS, score_threshold=0.9)
    assert c["confusion_matrix"]["labels"] == ["tool", "needle", "background"]
    assert c["confusion_matrix"]["counts"] == [[1, 0, 2], [1, 0, 0], [1, 1, 0]]
    assert c["accuracy"] == pytest.approx(1 / 6) and c["n_dets_kept"] == 4
    # at 0.5: the 0.8 needle finds box 1; the 0.6 tool finds box 2 already taken by the 0.91 needle
    c = detection.confusion(gt, DETS, score_threshold=0.5)
    assert c["confusion_matrix"]["counts"] == [[1, 0, 3], [1, 1, 0], [1, 0, 0]]
    assert c["accuracy"] == pytest.approx(2 / 7)


def test_perfect_predictions_and_fail_under(tmp_path):
    data = make_file(tmp_path / "d.h5")
    gt = export(tmp_path, data)
    perfect = tmp_path / "perfect.json"
    perfect.write_text(json.dumps([{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"],
                                    "score": 0.99} for a in gt["annotations"]]))
    js = tmp_path / "p.json"
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", perfect, "--data", data, "--json-out", js,
                           "--fail-under", "map=0.999,accuracy=1")
    assert code == 0, err
    r = json.loads(js.read_text())
    assert r["map"] == 1.0 and r["map50"] == 1.0 and r["accuracy"] == 1.0
    assert all(v == pytest.approx(1.0, abs=1e-12) for v in r["per_class_ap"].values())
    # the hand-made detections miss the bar: exit 1, the JSON still written
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps(DETS))
    js2 = tmp_path / "d.json"
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", dets, "--data", data, "--json-out", js2,
                           "--fail-under", "map=0.9")
    assert code == 1 and "map=" in err and js2.exists()
    # an existing --json-out (or its PNG) is refused without --force, before any scoring
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", dets, "--data", data, "--json-out", js2)
    assert code == 2 and "--force" in err
    js3 = tmp_path / "e.json"
    (tmp_path / "e_pr.png").write_bytes(b"old")
    code, _, err = run_cli("eval", "--metric", "map", "--predictions", dets, "--data", data, "--json-out", js3)
    assert code == 2 and "e_pr.png" in err and not js3.exists()
    assert run_cli("eval", "--metric", "map", "--predictions", dets, "--data", data, "--json-out", js3,
                   "--force")[0] == 0
    # --score-threshold reaches the confusion matrix, not mAP
    code, out, _ = run_cli("eval", "--metric", "map", "--predictions", dets, "--data", data, "--score-threshold", "0.5")
    r5 = json.loads(out)
    assert r5["accuracy"] == pytest.approx(2 / 7) and r5["map"] == pytest.approx(json.loads(js2.read_text())["map"])


def _one_error_line(args, *must):
    code, out, err = run_cli(*args)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    for m in must:
        assert m in lines[0], (m, lines[0])
    return lines[0]


@pytest.mark.parametrize("edit, field, words", [
    (lambda d: d[2].pop("category_id"), "[2].category_id", "missing field"),
    (lambda d: d[1].update(image_id=9), "[1].image_id", "unknown image_id 9"),
    (lambda d: d[0].update(category_id=7), "[0].category_id", "unknown category_id 7"),
    (lambda d: d[3].update(bbox=[1, 2, 3]), "[3].bbox", "[x, y, w, h]"),
    (lambda d: d[4].update(score="high"), "[4].score", "finite number"),
])
def test_bad_box_predictions(tmp_path, edit, field, words):
    data = make_file(tmp_path / "d.h5")
    dets = copy.deepcopy(DETS)
    edit(dets)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(dets))
    js = tmp_path / "r.json"
    _one_error_line(["eval", "--metric", "map", "--predictions", p, "--data", data, "--json-out", js],
                    "bad.json", field, words)
    assert not js.exists()


def test_checkpoint_or_predictions(tmp_path):
    data = make_file(tmp_path / "d.h5")
    p = tmp_path / "dets.json"
    p.write_text(json.dumps(DETS))
    _one_error_line(["eval", "--metric", "map", "--data", data], "exactly one of --checkpoint and --predictions")
    _one_error_line(["eval", "--metric", "map", "--data", data, "--predictions", p, "--checkpoint", tmp_path],
                    "exactly one")
    _one_error_line(["eval", "--metric", "map", "--data", data, "--checkpoint", tmp_path], "no checkpoint here")
    _one_error_line(["eval", "--metric", "euclid", "--data", data, "--predictions", p], "--metric euclid")
    p.write_text("{not json")
    _one_error_line(["eval", "--metric", "map", "--data", data, "--predictions", p], "dets.json", "not valid JSON")


def test_split_restricts_images(tmp_path):
    """An image split scores only its images; predictions on the others are ignored, not errors."""
    import h5py

    data = make_file(tmp_path / "d.h5")
    with h5py.File(data, "r+") as h5:
        h5.create_group("image_mask/test").create_dataset("images", data=np.array([0, 2], np.int64))
    p = tmp_path / "dets.json"
    p.write_text(json.dumps(DETS))
    code, out, err = run_cli("eval", "--metric", "map", "--predictions", p, "--data", data, "--split", "test")
    assert code == 0, err
    r = json.loads(out)
    assert r["n_images"] == 2 and r["n_gt"] == 2 and r["n_dets_outside_split"] == 2
    gt = export(tmp_path, data)
    sub = {**gt, "images": [im for im in gt["images"] if im["id"] in (0, 2)],
           "annotations": [a for a in gt["annotations"] if a["image_id"] in (0, 2)]}
    (tmp_path / "sub.json").write_text(json.dumps(sub))
    (tmp_path / "subdets.json").write_text(json.dumps([d for d in DETS if d["image_id"] in (0, 2)]))
    stats = cocoeval_direct(tmp_path / "sub.json", tmp_path / "subdets.json")
    assert r["map"] == pytest.approx(stats[0], abs=1e-12)


def test_no_predictions_scores_zero(tmp_path):
    data = make_file(tmp_path / "d.h5")
    p = tmp_path / "none.json"
    p.write_text("[]")
    code, out, err = run_cli("eval", "--metric", "map", "--predictions", p, "--data", data)
    assert code == 0, err
    r = json.loads(out)
    assert r["map"] == 0.0 and r["per_class_ap"] == {"tool": 0.0, "needle": 0.0} and r["accuracy"] == 0.0


def test_real_voc_raccoon(realdata, tmp_path):
    root = realdata / "voc_raccoon"
    if not root.exists():
        pytest.skip("voc_raccoon not present")
    data = tmp_path / "raccoon.h5"
    code, _, err = run_cli("ingest", "images", root / "images", "--labels", "voc", "-o", data)
    assert code == 0, err
    gt = export(tmp_path, data)
    n_obj = sum(len(re.findall(r"<object>", p.read_text())) for p in (root / "annotations").glob("*.xml"))
    assert len(gt["images"]) == 60 and len(gt["annotations"]) == n_obj
    perfect = [{"image_id": a["image_id"], "category_id": a["category_id"], "bbox": a["bbox"], "score": 1.0}
               for a in gt["annotations"]]
    rng = np.random.default_rng(0)
    perturbed = []
    for d in perfect:
        x, y, w, h = d["bbox"]
        s = float(rng.uniform(0.7, 1.0))
        perturbed.append({**d, "bbox": [x + rng.normal(0, 0.08) * w, y + rng.normal(0, 0.08) * h, w * s, h * s],
                          "score": float(rng.uniform(0.3, 1.0))})
    for name, dets in (("perfect", perfect), ("perturbed", perturbed)):
        p = tmp_path / f"{name}.json"
        p.write_text(json.dumps(dets))
        js = tmp_path / f"{name}_r.json"
        code, _, err = run_cli("eval", "--metric", "map", "--predictions", p, "--data", data, "--json-out", js)
        assert code == 0, err
        r = json.loads(js.read_text())
        stats = cocoeval_direct(tmp_path / "gt.json", p)
        assert r["map"] == stats[0] and r["map50"] == stats[1]
        if name == "perfect":
            assert r["map"] == 1.0 and r["accuracy"] == 1.0
        else:
            assert r["map"] < 0.95
