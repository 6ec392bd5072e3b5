"""Fuzz inputs for the image, label, video and surgkit-HDF5 readers (see :mod:`fuzzing.fuzz_inputs`)."""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from fuzzing import fuzz_mutate as M
from fuzzing.fuzz_inputs import Case, _opt

# stem -> (height, width, extension), small so that a decode costs nothing
IMAGES = {"a_small": (6, 8, ".png"), "b_tall": (12, 10, ".jpg"), "c_other": (5, 7, ".bmp")}
BOXES = {"a_small": [("tool", 1, 1, 6, 5)], "b_tall": [("tool", 0, 0, 10, 12), ("needle", 2, 3, 6, 9)],
         "c_other": [("needle", 1, 0, 7, 5)]}


@functools.lru_cache(maxsize=1)
def _image_bytes() -> dict[str, bytes]:
    import cv2

    out = {}
    for i, (stem, (h, w, ext)) in enumerate(IMAGES.items()):
        img = np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)
        ok, buf = cv2.imencode(ext, img)
        assert ok
        out[stem] = buf.tobytes()
    return out


def _image_folder(data, d: Path) -> Path:
    """The three images, one of them maybe byte-edited (or renamed to another extension)."""
    folder = d / "images"
    folder.mkdir()
    hit = data.draw(st.sampled_from([None, None, *IMAGES]), label="image hit")
    for stem, b in _image_bytes().items():
        ext = IMAGES[stem][2]
        if stem == hit:
            b = M.maybe_raw(data, b, 3)
            if data.draw(st.integers(0, 9), label="ext swap") == 0:
                ext = data.draw(st.sampled_from([".png", ".jpg", ".tif", ".webp", ".bmp"]), label="ext")
        (folder / f"{stem}{ext}").write_bytes(b)
    return folder


def _depth(data, d: Path) -> list[str]:
    """Sometimes a --depth-dir of 16-bit PNGs (mm) or .npy files (m), one maybe broken."""
    if data.draw(st.integers(0, 2), label="depth") != 0:
        return []
    import cv2

    dd = d / "depth"
    dd.mkdir()
    hit = data.draw(st.sampled_from(list(IMAGES)), label="depth hit")
    for stem, (h, w, _) in IMAGES.items():
        if data.draw(st.booleans(), label="npy"):
            a = np.full((h, w), 0.25, np.float32)
            if stem == hit:
                shape = data.draw(st.sampled_from([(h, w), (w, h), (h, w, 1), (h, w, 3), (0,), ()]), label="shape")
                dtype = data.draw(st.sampled_from(["float32", "float64", "int16", "uint8", "complex64", "U3"]))
                a = np.zeros(shape, dtype=dtype) if shape != (h, w) else a.astype(dtype)
                if a.size and a.dtype.kind == "f":
                    with np.errstate(all="ignore"):
                        a.flat[0] = float(M.number(data))
            import io

            buf = io.BytesIO()
            np.save(buf, a, allow_pickle=False)
            b = buf.getvalue()
            name = f"{stem}.npy"
        else:
            ok, buf = cv2.imencode(".png", np.full((h, w), 250, np.uint16))
            b, name = buf.tobytes(), f"{stem}.png"
        (dd / name).write_bytes(M.maybe_raw(data, b, 2) if stem == hit else b)
    return ["--depth-dir", str(dd)]


def _image_opts(data) -> list[str]:
    return _opt(data, "--size", ["4x4", "0x0", "-1x5", "99999x99999", "10x", "abc", "1e3x2", "8x6"]) + \
        _opt(data, "--classes", ["tool", "tool,needle", ",", "needle,tool,tool", "x"]) + \
        _opt(data, "--episode", ["", "a/b", "..", "ep 1", "images"]) + (["--allow-nan"] if data.draw(st.booleans()) else [])


def images(data, d: Path) -> Case:
    folder = _image_folder(data, d)
    out = d / "out.h5"
    return Case(["ingest", "images", str(folder), "--labels", "none", "-o", str(out)] + _depth(data, d)
                + _image_opts(data), out=out)


def coco(data, d: Path) -> Case:
    folder = _image_folder(data, d)
    ids = {stem: i + 1 for i, stem in enumerate(IMAGES)}
    cats = {"tool": 7, "needle": 3}
    doc = {"images": [{"id": ids[s], "file_name": f"{s}{e}", "height": h, "width": w} for s, (h, w, e) in IMAGES.items()],
           "categories": [{"id": i, "name": n} for n, i in cats.items()], "annotations": []}
    for stem, objs in BOXES.items():
        for name, x0, y0, x1, y1 in objs:
            doc["annotations"].append({"id": len(doc["annotations"]) + 1, "image_id": ids[stem],
                                       "category_id": cats[name], "bbox": [x0, y0, x1 - x0, y1 - y0]})
    doc = M.mutate_doc(data, doc)
    ann = d / "annotations.json"
    ann.write_bytes(M.maybe_raw(data, M.encode(data, json.dumps(doc)), 2))
    out = d / "out.h5"
    return Case(["ingest", "images", str(folder), "--labels", "coco", "--ann", str(ann), "-o", str(out)]
                + _image_opts(data), out=out)


VOC_PROLOGUES = ['<?xml version="1.0"?>', '<!DOCTYPE a [<!ENTITY e "x">]>',
                 '<!DOCTYPE a [<!ENTITY x0 "ha"><!ENTITY x1 "&x0;&x0;&x0;&x0;">]>',
                 '<!DOCTYPE a [<!ENTITY s SYSTEM "file:///etc/passwd">]>', '<?xml version="1.0" encoding="latin-1"?>']


def _voc_xml(data, stem: str, objs: list, hit: bool) -> str:
    import xml.etree.ElementTree as ET

    h, w, ext = IMAGES[stem]
    root = ET.Element("annotation")
    ET.SubElement(root, "filename").text = f"{stem}{ext}"
    size = ET.SubElement(root, "size")
    for tag, v in (("width", w), ("height", h), ("depth", 3)):
        ET.SubElement(size, tag).text = str(v)
    for name, x0, y0, x1, y1 in objs:
        o = ET.SubElement(root, "object")
        ET.SubElement(o, "name").text = name
        bb = ET.SubElement(o, "bndbox")
        for tag, v in (("xmin", x0 + 1), ("ymin", y0 + 1), ("xmax", x1), ("ymax", y1)):
            ET.SubElement(bb, tag).text = str(v)
    prologue = ""
    if hit:
        for _ in range(data.draw(st.integers(0, 3), label="xml ops")):
            nodes = list(root.iter())
            node = data.draw(st.sampled_from(nodes), label="node")
            op = data.draw(st.sampled_from(["text", "text", "drop", "dup", "rename", "child"]), label="xml op")
            parent = next((p for p in root.iter() if node in list(p)), None)
            if op == "text":
                node.text = M.token(data)
            elif op == "drop" and parent is not None:
                parent.remove(node)
            elif op == "dup" and parent is not None:
                import copy

                parent.append(copy.deepcopy(node))
            elif op == "rename":
                node.tag = data.draw(st.sampled_from(["object", "name", "bndbox", "xmin", "x", "filename"]))
            elif op == "child":
                ET.SubElement(node, data.draw(st.sampled_from(["object", "bndbox", "name", "xmax"]))).text = M.token(data)
        if data.draw(st.integers(0, 4), label="prologue") == 0:
            prologue = data.draw(st.sampled_from(VOC_PROLOGUES), label="prologue text")
    try:
        body = ET.tostring(root, encoding="unicode")
    except ValueError:  # a token ElementTree cannot serialise (a control character)
        body = "<annotation/>"
    return prologue + body


def voc(data, d: Path) -> Case:
    folder = _image_folder(data, d)
    ann = d / "Annotations"
    ann.mkdir()
    hit = data.draw(st.sampled_from(list(IMAGES)), label="xml hit")
    for stem, objs in BOXES.items():
        text = _voc_xml(data, stem, objs, stem == hit)
        b = M.maybe_raw(data, M.encode(data, text), 2) if stem == hit else text.encode()
        (ann / f"{stem}.xml").write_bytes(b)
    out = d / "out.h5"
    return Case(["ingest", "images", str(folder), "--labels", "voc", "--ann", str(ann), "-o", str(out)]
                + _image_opts(data), out=out)


def keypoints(data, d: Path) -> Case:
    folder = _image_folder(data, d)
    rows = [["file", "x", "y", "visible", "name"]]
    for stem, (h, w, ext) in IMAGES.items():
        rows += [[f"{stem}{ext}", "1.5", "2.0", "1", "tip"], [f"{stem}{ext}", str(w - 1), str(h - 1), "0", "jaw"]]
    kp = d / "keypoints.csv"
    kp.write_bytes(M.table_file(data, rows))
    out = d / "out.h5"
    return Case(["ingest", "images", str(folder), "--labels", "keypoints", "--ann", str(kp), "-o", str(out)]
                + _image_opts(data), out=out)


# ------------------------------------------------------------------------------------ video

@functools.lru_cache(maxsize=1)
def _video_bytes() -> bytes:
    import tempfile

    import cv2

    with tempfile.TemporaryDirectory() as td:
        p = Path(td) / "v.avi"
        wr = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (16, 12))
        for i in range(12):
            f = np.full((12, 16, 3), 20, np.uint8)
            f[:, i % 12:i % 12 + 4] = (0, 0, 255)
            wr.write(f)
        wr.release()
        return p.read_bytes()


def _episode(n: int = 12):
    from surgkit.data import Annotations, Episode, ImageStream

    t = np.arange(n) / 30.0
    p1 = np.stack([np.sin(t), np.cos(t), 0.1 * t], 1) * 0.02
    return Episode(
        id="ep1", time_s=t, streams={"psm1_tip_m": p1, "tool_distance_m": np.abs(p1[:, 0])},
        stream_attrs={"psm1_tip_m": {"unit": "m", "columns": ["x", "y", "z"]},
                      "tool_distance_m": {"unit": "m", "columns": ["distance"]}},
        labels={"gesture": (np.arange(n) // 5).astype(np.int16)}, label_names={"gesture": ["G1", "G2", "G3"]},
        attrs={"user": "A", "trial": "1", "source_file": "synthetic", "rate_hz": 30.0, "frame": "scene"},
        images={"main": ImageStream(rgb=np.zeros((2, 6, 8, 3), np.uint8), depth_m=np.ones((2, 6, 8)),
                                    frame_index=np.array([0, 5]), size_hw=np.array([[6, 8], [6, 8]]))},
        annotations=Annotations(camera="main", boxes_xyxy_px=np.array([[1, 1, 4, 4]]), boxes_frame=np.array([0]),
                                boxes_class=np.array([0]), class_names=["tool"],
                                keypoints_px=np.full((2, 1, 2), 2.0), keypoints_visible=np.full((2, 1), 2)))


@functools.lru_cache(maxsize=2)
def _h5_bytes(with_images: bool) -> bytes:
    import dataclasses
    import tempfile

    from surgkit.data import write_file

    ep = _episode()
    if not with_images:
        ep = dataclasses.replace(ep, images={}, annotations=None)
    with tempfile.TemporaryDirectory() as td:
        p = Path(td) / "f.h5"
        write_file(p, [ep], "test", splits={"train": ["ep1"], "test": []} if with_images else None)
        return p.read_bytes()


def video(data, d: Path) -> Case:
    h5 = d / "rec.h5"
    h5.write_bytes(_h5_bytes(False))
    v = d / data.draw(st.sampled_from(["v.avi", "v.mp4", "v.mkv", "v"]), label="video name")
    v.write_bytes(M.maybe_raw(data, _video_bytes(), 4))
    extra = _opt(data, "--stride", ["0", "1", "2", "100", "-1"]) + _opt(data, "--size", ["8x6", "0x0", "1x1", "x"]) + \
        _opt(data, "--offset", ["0", "-1", "nan", "inf", "1e300", "0.1"]) + \
        _opt(data, "--reencode", ["h264", "ffv1", "nope", ""]) + _opt(data, "--camera", ["left", "", "a/b", "main"]) + \
        _opt(data, "--max-mismatch", ["0", "nan", "-1"])
    return Case(["ingest", "video", str(v), "--into", str(h5), "--episode",
                 data.draw(st.sampled_from(["ep1"] * 5 + ["nope", ""]), label="episode")] + extra, edits=h5)


# ------------------------------------------------------------------------------------ surgkit HDF5

def _h5_value(data):
    kind = data.draw(st.integers(0, 6), label="h5 value kind")
    if kind == 0:
        return M.token(data)
    if kind == 1:
        return M.number(data) if data.draw(st.booleans()) else float(M.number(data))
    if kind == 2:
        return json.dumps(M.json_value(data, 1), allow_nan=True)
    shape = data.draw(st.sampled_from([(), (0,), (1,), (3,), (5, 2), (2, 3, 4), (12,), (12, 3), (0, 4)]), label="shape")
    dtype = data.draw(st.sampled_from(["f8", "f4", "i8", "i2", "u1", "b1", "S4", "c8"]), label="dtype")
    a = np.zeros(shape, dtype=dtype)
    if a.size and a.dtype.kind in "fc":
        with np.errstate(all="ignore"):  # a huge number becomes inf in float32: wanted
            a.flat[data.draw(st.integers(0, a.size - 1))] = float(M.number(data))
    return a


def _mutate_h5(data, p: Path) -> None:
    import h5py

    with h5py.File(p, "r+") as h5:
        for _ in range(data.draw(st.integers(1, 3), label="h5 ops")):
            names: list[str] = []
            h5.visit(names.append)
            try:  # h5py refuses some edits (a name that exists, an odd value): skip those
                name = data.draw(st.sampled_from(["/", *names]), label="object")
                obj = h5[name]
                op = data.draw(st.sampled_from(["attr", "attr", "del_attr", "delete", "replace", "replace", "link",
                                                "group"]), label="h5 op")
                if op == "attr":
                    keys = list(obj.attrs) + ["format_version", "rate_hz", "names", "unit", "kind", "columns"]
                    obj.attrs[data.draw(st.sampled_from(keys), label="attr")] = _h5_value(data)
                elif op == "del_attr" and len(obj.attrs):
                    del obj.attrs[data.draw(st.sampled_from(list(obj.attrs)), label="attr")]
                elif op == "delete" and name != "/":
                    del h5[name]
                elif op == "replace" and name != "/":
                    del h5[name]
                    v = _h5_value(data)
                    if isinstance(v, np.ndarray) and data.draw(st.integers(0, 9), label="declared huge") == 0:
                        h5.create_dataset(name, shape=(10 ** 9,) + v.shape[1:], dtype=v.dtype, chunks=True)
                    else:
                        h5[name] = v
                elif op == "link" and name != "/":
                    del h5[name]
                    h5[name] = h5py.SoftLink(data.draw(st.sampled_from(["/", "/nope", "/episodes", name])))
                elif op == "group" and isinstance(obj, h5py.Group):
                    obj.create_group(data.draw(st.sampled_from(["x", "ep2", "images", "mask", "streams"]), label="group"))
            except (ValueError, KeyError, TypeError, OSError):
                pass


def h5(data, d: Path) -> Case:
    p = d / "f.h5"
    p.write_bytes(_h5_bytes(data.draw(st.booleans(), label="with images")))
    if data.draw(st.integers(0, 2), label="structural") != 0:
        _mutate_h5(data, p)
    else:
        p.write_bytes(M.maybe_raw(data, p.read_bytes(), 3))
    cmd = data.draw(st.sampled_from(["validate", "info", "frames"]), label="command")
    if cmd == "validate":
        return Case(["data", "validate", str(p)])
    if cmd == "info":
        return Case(["data", "info", str(p), "--json"])
    out_dir = d / "frames"
    return Case(["data", "frames", str(p), "--episode", "ep1", "--index",
                 data.draw(st.sampled_from(["0", "0,1", "-1", "0:2", "5"]), label="index"), "-o", str(out_dir)],
                out_dir=out_dir)
