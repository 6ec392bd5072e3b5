"""surgkit ingest images: generated COCO / VOC / keypoint folders, depth, bad input, the real VOC set."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

from surgkit.data.format import SurgFile, open_file

# name -> (height, width, extension); different sizes exercise the padding
IMAGES = {"a_small": (30, 40, ".png"), "b_tall": (60, 50, ".png"), "c_wide": (45, 70, ".jpg")}


def make_rgb(h: int, w: int, seed: int) -> np.ndarray:
    """An RGB test picture: left half pure red, right half noise."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    img[:, : w // 2] = (255, 0, 0)
    return img


def write_images(folder: Path) -> dict[str, np.ndarray]:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rgbs = {}
    for i, (stem, (h, w, ext)) in enumerate(IMAGES.items()):
        rgb = make_rgb(h, w, i)
        ok, buf = cv2.imencode(ext, rgb[:, :, ::-1])  # OpenCV writes BGR
        assert ok
        (folder / f"{stem}{ext}").write_bytes(buf.tobytes())
        rgbs[stem] = rgb
    return rgbs


# per image: (class, x0, y0, x1, y1) in 0-based continuous px
BOXES = {
    "a_small": [("tool", 2, 3, 20, 25)],
    "b_tall": [("tool", 0, 0, 50, 60), ("needle", 10, 5, 30, 15)],
    "c_wide": [("needle", 60, 40, 70, 45), ("tool", 1, 1, 2, 2), ("tool", 5, 5, 35, 40)],
}


def write_voc(folder: Path, boxes=BOXES) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for stem, objs in boxes.items():
        h, w, ext = IMAGES[stem]
        parts = [f"<annotation><filename>{stem}{ext}</filename><size><width>{w}</width>"
                 f"<height>{h}</height><depth>3</depth></size>"]
        for name, x0, y0, x1, y1 in objs:
            # VOC stores 1-based inclusive corners
            parts.append(f"<object><name>{name}</name><bndbox><xmin>{x0 + 1}</xmin><ymin>{y0 + 1}</ymin>"
                         f"<xmax>{x1}</xmax><ymax>{y1}</ymax></bndbox></object>")
        parts.append("</annotation>")
        (folder / f"{stem}.xml").write_text("".join(parts))


def write_coco(path: Path, boxes=BOXES, cats=(("tool", 7), ("needle", 3))) -> None:
    ids = {stem: i + 1 for i, stem in enumerate(IMAGES)}
    cat_id = dict(cats)
    doc = {"images": [{"id": ids[s], "file_name": f"{s}{e}", "height": h, "width": w}
                      for s, (h, w, e) in IMAGES.items()],
           "categories": [{"id": i, "name": n} for n, i in cats],
           "annotations": []}
    for stem, objs in boxes.items():
        for name, x0, y0, x1, y1 in objs:
            doc["annotations"].append({"id": len(doc["annotations"]) + 1, "image_id": ids[stem],
                                       "category_id": cat_id.get(name, 99), "bbox": [x0, y0, x1 - x0, y1 - y0]})
    path.write_text(json.dumps(doc))


def _stored(out: Path):
    f = open_file(out)
    assert f.episode_ids() == ["images"]
    return f.load_episode("images")


def _imread_rgb(path: Path) -> np.ndarray:
    import cv2

    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _check_frames(out: Path, folder: Path, rgbs):
    """Each image is stored as its file's bytes, at its own size, and decodes like cv2.imread."""
    f = SurgFile(out)
    names = sorted(f"{s}{e}" for s, (_, _, e) in IMAGES.items())
    ep = f.load_episode("images")
    im = ep.images["main"]
    assert im.files == names and im.kind == "stills" and f.n_images("images", "main") == 3
    for i, fname in enumerate(names):
        stem = fname.rsplit(".", 1)[0]
        h, w, ext = IMAGES[stem]
        assert tuple(f.image_sizes("images", "main")[i]) == (h, w)
        data, enc = f.image_bytes("images", "main", i)
        assert data == (folder / fname).read_bytes() and enc == {".png": "png", ".jpg": "jpeg"}[ext]
        got = f.image("images", "main", i)
        assert got.shape == (h, w, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, _imread_rgb(folder / fname))
        np.testing.assert_array_equal(im.rgb[i], got)
        if ext == ".png":
            np.testing.assert_array_equal(got, rgbs[stem])  # lossless: exact, and in RGB order
        else:
            assert np.abs(got[:, : w // 2 - 2].astype(int) - [255, 0, 0]).max() < 40  # red stays red


def _expected_boxes(classes):
    names = sorted(f"{s}{e}" for s, (_, _, e) in IMAGES.items())
    rows = []
    for i, fname in enumerate(names):
        for c, *b in BOXES[fname.rsplit(".", 1)[0]]:
            rows.append((i, classes.index(c), b))
    return rows


def test_voc_folder(tmp_path):
    rgbs = write_images(tmp_path / "imgs")
    write_voc(tmp_path / "imgs")
    out = tmp_path / "voc.h5"
    code, stdout, stderr = run_cli("ingest", "images", tmp_path / "imgs", "--labels", "voc", "-o", out)
    assert code == 0, stderr
    ep = _stored(out)
    _check_frames(out, tmp_path / "imgs", rgbs)
    a = ep.annotations
    assert a.class_names == ["tool", "needle"]  # in order of appearance
    exp = _expected_boxes(a.class_names)
    n_objects = sum(len(re.findall(r"<object>", p.read_text())) for p in (tmp_path / "imgs").glob("*.xml"))
    assert len(a.boxes_xyxy_px) == n_objects == len(exp)
    for k, (frame, cls, box) in enumerate(exp):
        assert a.boxes_frame[k] == frame and a.boxes_class[k] == cls
        np.testing.assert_allclose(a.boxes_xyxy_px[k], box)
    assert ep.images["main"].attrs["color"] == "RGB"
    assert f"{n_objects} boxes" in stdout


def test_coco_and_resize(tmp_path):
    write_images(tmp_path / "imgs")
    ann = tmp_path / "coco.json"
    write_coco(ann)
    out = tmp_path / "coco.h5"
    code, _, stderr = run_cli("ingest", "images", tmp_path / "imgs", "--labels", "coco", "--ann", ann,
                              "--size", "32x16", "-o", out)
    assert code == 0, stderr
    ep = _stored(out)
    im, a = ep.images["main"], ep.annotations
    assert len(im.rgb) == 3 and all(r.shape == (16, 32, 3) for r in im.rgb) and (im.size_hw == [16, 32]).all()
    assert im.attrs["layout"] == "resized" and im.encoding == ["png"] * 3
    with SurgFile(out) as f:
        src = f.camera_group("images", "main")["source_size_hw"][()].tolist()
    assert src == [[h, w] for h, w, _ in (IMAGES[n] for n in sorted(IMAGES))]
    assert a.class_names == ["needle", "tool"]  # COCO category id order: 3, 7
    names = sorted(f"{s}{e}" for s, (_, _, e) in IMAGES.items())
    for k, (frame, cls, box) in enumerate(_expected_boxes(a.class_names)):
        h, w, _ = IMAGES[names[frame].rsplit(".", 1)[0]]
        scale = np.array([32 / w, 16 / h, 32 / w, 16 / h])
        assert a.boxes_frame[k] == frame and a.boxes_class[k] == cls
        np.testing.assert_allclose(a.boxes_xyxy_px[k], np.array(box) * scale, rtol=1e-6)
    # the left half of every picture is red, whatever its size
    rgb = np.stack(list(im.rgb))
    assert (rgb[:, :, :12, 0] > 200).all() and (rgb[:, :, :12, 1:] < 60).all()


def test_keypoints_and_depth(tmp_path):
    import cv2

    write_images(tmp_path / "imgs")
    kp = tmp_path / "kp.csv"
    kp.write_text("file,x,y,visible\n"
                  "a_small.png,1.5,2.0,1\na_small.png,39,29,0\n"
                  "b_tall.png,10,50,1\n")
    dd = tmp_path / "depth"
    dd.mkdir()
    mm = np.random.default_rng(0).integers(0, 5000, (30, 40), dtype=np.uint16)
    assert cv2.imwrite(str(dd / "a_small.png"), mm)
    np.save(dd / "b_tall.npy", np.full((60, 50), 0.25, dtype=np.float32))
    np.save(dd / "c_wide.npy", np.linspace(0, 1, 45 * 70, dtype=np.float32).reshape(45, 70))
    out = tmp_path / "kp.h5"
    code, stdout, stderr = run_cli("ingest", "images", tmp_path / "imgs", "--labels", "keypoints", "--ann", kp,
                                   "--depth-dir", dd, "-o", out)
    assert code == 0, stderr
    ep = _stored(out)
    a, im = ep.annotations, ep.images["main"]
    assert a.keypoints_px.shape == (3, 2, 2)
    np.testing.assert_allclose(a.keypoints_px[0], [[1.5, 2.0], [39, 29]])
    np.testing.assert_array_equal(a.keypoints_visible, [[2, 0], [2, 0], [0, 0]])  # 0/1 -> absent/visible
    np.testing.assert_allclose(im.depth_m[0], mm / 1000.0, rtol=1e-6)  # mm -> m, exact in 0.1 mm units
    np.testing.assert_allclose(im.depth_m[1], 0.25)
    lin = np.linspace(0, 1, 45 * 70, dtype=np.float32).reshape(45, 70)
    assert np.abs(im.depth_m[2] - lin).max() <= 0.5e-4 + 1e-7  # stored to the nearest 0.1 mm
    with SurgFile(out) as f:
        d = f.camera_group("images", "main")["depth"]
        assert d.attrs["depth_unit_m"] == 1e-4 and d.attrs["depth_max_m"] == pytest.approx(6.5535)
    # a depth beyond what 16 bits of 0.1 mm hold is refused, not clipped
    np.save(dd / "b_tall.npy", np.full((60, 50), 7.0, dtype=np.float32))
    _refused(["ingest", "images", tmp_path / "imgs", "--labels", "keypoints", "--ann", kp, "--depth-dir", dd,
              "-o", tmp_path / "kp2.h5"], tmp_path / "kp2.h5", "b_tall.npy", "6.5535 m")
    np.save(dd / "b_tall.npy", np.full((60, 50), 0.25, dtype=np.float32))
    # negative depth and a depth map of the wrong size are refused
    np.save(dd / "c_wide.npy", np.full((45, 70), -0.1, dtype=np.float32))
    _refused(["ingest", "images", tmp_path / "imgs", "--labels", "keypoints", "--ann", kp, "--depth-dir", dd,
              "-o", tmp_path / "kp2.h5"], tmp_path / "kp2.h5", "c_wide.npy", "negative depth")
    np.save(dd / "c_wide.npy", np.zeros((10, 10), dtype=np.float32))
    _refused(["ingest", "images", tmp_path / "imgs", "--labels", "keypoints", "--ann", kp, "--depth-dir", dd,
              "-o", tmp_path / "kp2.h5"], tmp_path / "kp2.h5", "c_wide.npy", "shape")


def _refused(args, out: Path, *must):
    code, stdout, stderr = run_cli(*args)
    assert code == 2, (stdout, stderr)
    lines = [ln for ln in stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in stderr, stderr
    for m in must:
        assert m in lines[0], (m, lines[0])
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))
    return lines[0]


def test_bad_input(tmp_path):
    out = tmp_path / "o.h5"
    imgs = tmp_path / "imgs"
    write_images(imgs)
    write_voc(imgs)
    _refused(["ingest", "images", tmp_path / "nope", "--labels", "voc", "-o", out], out, "nope", "no such folder")
    # missing annotation file
    _refused(["ingest", "images", imgs, "--labels", "coco", "--ann", tmp_path / "missing.json", "-o", out], out,
             "missing.json", "not found")
    empty = tmp_path / "empty.json"
    empty.write_text("")
    _refused(["ingest", "images", imgs, "--labels", "coco", "--ann", empty, "-o", out], out, "empty.json", "empty")
    # unknown class: a category id not in the COCO categories, and a VOC name outside --classes
    coco = tmp_path / "c.json"
    write_coco(coco, cats=(("tool", 7),))
    _refused(["ingest", "images", imgs, "--labels", "coco", "--ann", coco, "-o", out], out, "c.json",
             "unknown class id 99", "annotations[2]")
    _refused(["ingest", "images", imgs, "--labels", "voc", "--classes", "tool", "-o", out], out,
             "b_tall.xml", "unknown class 'needle'", "object 1")
    # box outside its image (b_tall is 50 px wide)
    bad = tmp_path / "badbox"
    write_images(bad)
    write_voc(bad, {**BOXES, "b_tall": [("tool", 0, 0, 50, 60), ("tool", 10, 10, 58, 20)]})
    _refused(["ingest", "images", bad, "--labels", "voc", "-o", out], out, "b_tall.xml", "object 1", "outside")
    coco_bad = tmp_path / "cb.json"
    write_coco(coco_bad, {**BOXES, "a_small": [("tool", -3, 0, 10, 10)]})
    _refused(["ingest", "images", imgs, "--labels", "coco", "--ann", coco_bad, "-o", out], out,
             "cb.json", "a_small.png: box 0", "outside")
    # an image that cannot be decoded
    (imgs / "d_broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really a png" * 10)
    _refused(["ingest", "images", imgs, "--labels", "voc", "-o", out], out, "d_broken.png", "cannot decode")
    (imgs / "d_broken.png").write_bytes(b"")
    _refused(["ingest", "images", imgs, "--labels", "voc", "-o", out], out, "d_broken.png", "empty")
    (imgs / "d_broken.png").unlink()
    # keypoint CSV with a missing column and a NaN
    kp = tmp_path / "kp.csv"
    kp.write_text("file,x,visible\na_small.png,1,1\n")
    _refused(["ingest", "images", imgs, "--labels", "keypoints", "--ann", kp, "-o", out], out, "kp.csv", "'y'")
    kp.write_text("file,x,y,visible\na_small.png,1,2,1\nb_tall.png,,3,1\n")
    _refused(["ingest", "images", imgs, "--labels", "keypoints", "--ann", kp, "-o", out], out, "kp.csv",
             "row 2", "'x'", "--allow-nan")
    # existing output is kept unless --force
    out.write_bytes(b"old")
    code, _, stderr = run_cli("ingest", "images", imgs, "--labels", "voc", "-o", out)
    assert code == 2 and "--force" in stderr and out.read_bytes() == b"old"
    assert run_cli("ingest", "images", imgs, "--labels", "voc", "-o", out, "--force")[0] == 0
    assert len(_stored(out).images["main"].rgb) == 3


def _png_header(w: int, h: int) -> bytes:
    """A PNG that declares w x h pixels and holds none (a decompression bomb's header)."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IEND", b"")


def test_refuses_bombs_and_links_out_of_the_folder(tmp_path):
    imgs = tmp_path / "imgs"
    write_images(imgs)
    out = tmp_path / "o.h5"
    (imgs / "z_bomb.png").write_bytes(_png_header(20000, 20000))
    _refused(["ingest", "images", imgs, "--labels", "none", "-o", out], out, "z_bomb.png", "20000x20000",
             "decompression bomb")
    (imgs / "z_bomb.png").unlink()
    outside = tmp_path / "elsewhere.png"
    (imgs / "a_small.png").rename(outside)
    (imgs / "a_small.png").symlink_to(outside)
    _refused(["ingest", "images", imgs, "--labels", "none", "-o", out], out, "a_small.png", "outside the folder")
    (imgs / "a_small.png").unlink()
    (imgs / "a_small.png").symlink_to(imgs / "b_tall.png")  # a link inside the folder is fine
    assert run_cli("ingest", "images", imgs, "--labels", "none", "-o", out)[0] == 0


def test_other_formats_as_png_and_exif_orientation(tmp_path):
    import cv2
    from PIL import Image

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rgb = make_rgb(20, 30, 5)
    assert cv2.imwrite(str(imgs / "a.bmp"), rgb[:, :, ::-1])
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display": OpenCV applies it when decoding
    Image.fromarray(rgb).save(imgs / "b.jpg", exif=exif.tobytes(), quality=90)
    out = tmp_path / "o.h5"
    code, stdout, stderr = run_cli("ingest", "images", imgs, "--labels", "none", "-o", out)
    assert code == 0, stderr
    assert "(1 jpeg, 1 png)" in stdout
    f = SurgFile(out)
    assert f.image_bytes("images", "main", 0)[1] == "png"
    np.testing.assert_array_equal(f.image("images", "main", 0), rgb)  # BMP -> PNG, losslessly
    assert f.image_bytes("images", "main", 1)[0] == (imgs / "b.jpg").read_bytes()
    assert f.image_sizes("images", "main").tolist() == [[20, 30], [30, 20]]
    np.testing.assert_array_equal(f.image("images", "main", 1), _imread_rgb(imgs / "b.jpg"))
    from surgkit.data.validate import validate_file

    assert validate_file(out).ok


def test_real_voc_raccoon(realdata, tmp_path):
    root = realdata / "voc_raccoon"
    if not root.exists():
        pytest.skip("voc_raccoon not present")
    out = tmp_path / "raccoon.h5"
    code, stdout, stderr = run_cli("ingest", "images", root / "images", "--labels", "voc", "-o", out)
    assert code == 0, stderr
    files = sorted((root / "images").glob("*.jpg"))
    n_obj = sum(len(re.findall(r"<object>", p.read_text())) for p in (root / "annotations").glob("*.xml"))
    f = open_file(out)
    assert f.n_images("images", "main") == len(files) == 60
    assert f.group("images")["annotations/boxes_xyxy_px"].shape == (n_obj, 4)
    folder_bytes = sum(p.stat().st_size for p in files)
    assert out.stat().st_size <= 1.1 * folder_bytes, (out.stat().st_size, folder_bytes)
    for i, p in enumerate(files):
        assert f.image_bytes("images", "main", i)[0] == p.read_bytes()
    for i in (0, 17, 59):  # decoding all 60 is the measurement; three keep the test short
        np.testing.assert_array_equal(f.image("images", "main", i), _imread_rgb(files[i]))
    validate = pytest.importorskip("surgkit.data.validate")
    report = validate.validate_file(out)
    assert report.ok, report.format()
    assert report.images == 60 and report.boxes == n_obj
