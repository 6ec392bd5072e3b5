"""``surgkit data info``: what a surgkit file holds, as a dict (for pipelines) or a rich tree.

The dict is the contract pipelines read (``surgkit data info FILE --json``); see
docs/FORMAT.md for the keys.  Reading is lazy: only ``time_s``, label codes,
stream values and per-image tables (sizes, encodings) are read; no image is decoded.
"""
from __future__ import annotations

import json

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data import image_store
from surgkit.data.camera_model import CameraGeometry
from surgkit.data.format import SurgFile, json_attr, read_attr
from surgkit.data.h5io import layout_errors


def _read(ds: h5py.Dataset, path: Path, fld: str) -> np.ndarray:
    if not isinstance(ds, h5py.Dataset):
        raise SurgkitError(f"is a {type(ds).__name__}, expected a dataset", path=path, field=fld)
    if ds.dtype.kind == "c":  # no surgkit dataset is complex; its min/max and casts would be wrong
        raise SurgkitError(f"holds complex numbers ({ds.dtype}); surgkit stores real ones", path=path, field=fld)
    try:
        return np.asarray(ds[()])  # a scalar dataset reads as a Python scalar or bytes
    except (OSError, ValueError, TypeError) as e:
        raise SurgkitError(f"cannot read dataset ({' '.join(str(e).split())[:120]})", path=path, field=fld) from None


def _int_codes(ds: Any, path: Path, fld: str) -> np.ndarray:
    """Integer codes (labels, box classes) of ``ds``; codes that are not finite integers are the
    one-line error, and values out of int64's range count as unknown codes, without a warning."""
    raw = np.asarray(_read(ds, path, fld))
    if raw.dtype.kind in "iub":
        return raw.astype(np.int64)
    if raw.dtype.kind != "f" or not np.all(np.isfinite(raw)):
        raise SurgkitError(f"codes must be finite integers, got {raw.dtype}", path=path, field=fld)
    with np.errstate(invalid="ignore", over="ignore"):
        return raw.astype(np.int64)


def _num(v: Any) -> Any:
    """Plain python number for JSON (NaN becomes None)."""
    v = v.item() if isinstance(v, np.generic) else v
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def _plain(v: Any) -> Any:
    """An attribute value as JSON can hold it: arrays as lists, bytes decoded, anything else
    (complex, compound) as its text."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    v = _num(v)
    return v if v is None or isinstance(v, (str, int, float, bool)) else str(v)


def _attrs(a: h5py.AttributeManager) -> dict[str, Any]:
    return {k: _plain(json_attr(a, k)) for k in a}


def _stream_info(d: h5py.Dataset, path: Path, fld: str) -> dict[str, Any]:
    a = _read(d, path, fld)
    flat = a.reshape(len(a), -1) if a.ndim >= 1 and len(a) else np.zeros((0, 0))
    info: dict[str, Any] = {"shape": list(a.shape), "dtype": str(a.dtype),
                            "unit": read_attr(d.attrs["unit"]) if "unit" in d.attrs else None,
                            "columns": json_attr(d.attrs, "columns", [])}
    if flat.size and flat.dtype.kind in "fiub":
        f = flat.astype(np.float64)
        fin = np.isfinite(f)
        seen = fin.any(axis=0)  # ranges ignore NaN/inf; a column with no finite value gets None
        mn = np.where(fin, f, np.inf).min(axis=0)
        mx = np.where(fin, f, -np.inf).max(axis=0)
        info["min"] = [float(mn[i]) if seen[i] else None for i in range(len(mn))]
        info["max"] = [float(mx[i]) if seen[i] else None for i in range(len(mx))]
        info["nonfinite"] = int((~fin).sum())
    else:
        info["min"] = info["max"] = []
        info["nonfinite"] = 0
    return info


def _geometry_info(g: CameraGeometry | None) -> dict[str, Any] | None:
    if g is None:
        return None
    return {"width_px": g.width_px, "height_px": g.height_px, "fx": _num(g.fx), "fy": _num(g.fy),
            "cx": _num(g.cx), "cy": _num(g.cy), "K": [[_num(v) for v in row] for row in g.K.tolist()],
            "distortion": [_num(v) for v in g.distortion.tolist()], "model": g.model, "source": g.source,
            "frame": g.frame, "T_frame_camera": g.T_frame_camera.tolist() if g.T_frame_camera is not None else None}


def _camera_info(ig: h5py.Group, path: Path, fld: str) -> dict[str, Any] | None:
    """One camera: kind, count, sizes, encodings, depth and geometry (no pixel is decoded)."""
    try:
        kind = image_store.camera_kind(ig)
    except SurgkitError:
        return None  # neither layout: `data validate` says what is wrong
    if "size_hw" in ig:
        s = _read(ig["size_hw"], path, f"{fld}/size_hw").reshape(-1, 2)
    else:
        s = image_store.image_sizes(ig)
    m = int(len(s))
    if kind == image_store.DENSE:
        rgb = ig["rgb"]
        stored = [int(rgb.shape[1]), int(rgb.shape[2])] if rgb.ndim >= 3 else [0, 0]
        chunks, comp = (list(rgb.chunks) if rgb.chunks else None), rgb.compression
        encodings = {"raw": m}
    else:
        stored = [int(s[:, 0].max()), int(s[:, 1].max())] if m else [0, 0]  # no padding: the largest image
        chunks = comp = None
        if kind == "stills" and "encoding" in ig:
            vals, cnt = np.unique([str(read_attr(e)) for e in _read(ig["encoding"], path, f"{fld}/encoding")],
                                  return_counts=True)
            encodings = {str(v): int(c) for v, c in zip(vals, cnt)}
        else:
            encodings = {str(read_attr(ig.attrs.get("codec", "video"))): m}
    uniq, cnt = np.unique(s, axis=0, return_counts=True) if m else (np.zeros((0, 2)), [])
    out: dict[str, Any] = {
        "count": m, "kind": kind, "stored_hw": stored, "depth": "depth" in ig or "depth_m" in ig,
        "sizes": [{"h": int(u[0]), "w": int(u[1]), "count": int(c)} for u, c in zip(uniq, cnt)],
        "chunks": chunks, "compression": comp, "encodings": encodings,
        "depth_unit_m": image_store.depth_unit_m(ig),
        "geometry": _geometry_info(image_store.camera_geometry(ig)),
    }
    if kind == "video" and "video" in ig:
        out["video_bytes"] = int(ig["video"].shape[0])
    if "align_rule" in ig.attrs or "fps" in ig.attrs:
        from surgkit.data.readers.video import image_alignment  # attrs only; no cv2 import

        out["alignment"] = image_alignment(ig)
    return out


def episode_info(f: SurgFile, eid: str) -> dict[str, Any]:
    """Summary of one episode (see :func:`info`)."""
    path = f.path
    g = f.group(eid)
    base = f"episodes/{eid}"
    t = _read(g["time_s"], path, f"{base}/time_s") if "time_s" in g else np.zeros(0)
    if t.ndim != 1 or t.dtype.kind not in "fiu":
        raise SurgkitError(f"time_s must be 1-D seconds, has {t.dtype} {t.shape}", path=path, field=f"{base}/time_s")
    n = int(len(t))
    attrs = _attrs(g.attrs)
    rate = attrs.get("rate_hz")
    try:
        rate = float(rate) if rate is not None else None
    except (TypeError, ValueError):
        rate = None
    dt = np.diff(t) if n >= 2 else np.zeros(0)
    med = float(np.median(dt)) if len(dt) else 0.0
    ep: dict[str, Any] = {
        "id": eid,
        "frames": n,
        "duration_s": float(t[-1] - t[0]) if n >= 2 else 0.0,
        "rate_hz": rate,
        "measured_rate_hz": (1.0 / med) if med > 0 else None,
        "attrs": attrs,
        "streams": {},
        "label_counts": {},
        "unlabelled": {},
        "label_names": {},
        "images": {},
        "boxes": 0,
        "keypoints": 0,
    }
    if "streams" in g:
        for name, d in g["streams"].items():
            if isinstance(d, h5py.Dataset):
                ep["streams"][name] = _stream_info(d, path, f"{base}/streams/{name}")
    if "labels" in g:
        for name, d in g["labels"].items():
            names = json_attr(d.attrs, "names", [])
            # names are shown as text whatever a damaged file holds (a dict is not a label name)
            names = [n if isinstance(n, str) else json.dumps(n, default=str) for n in names] \
                if isinstance(names, list) else []
            codes = _int_codes(d, path, f"{base}/labels/{name}").reshape(-1)
            vals, cnt = np.unique(codes, return_counts=True)
            counts: dict[str, int] = {}
            other = 0
            for v, c in zip(vals.tolist(), cnt.tolist()):
                if 0 <= v < len(names):
                    counts[str(names[v])] = int(c)
                elif v != -1:
                    other += int(c)
            # Only labels that occur: equal to a Counter over the source's label column.
            ep["label_counts"][name] = counts
            ep["unlabelled"][name] = int(cnt[vals == -1].sum())
            ep["label_names"][name] = names
            if other:
                ep.setdefault("invalid_label_codes", {})[name] = other
    if "images" in g:
        for cam, ig in g["images"].items():
            if isinstance(ig, h5py.Group):
                ci = _camera_info(ig, path, f"{base}/images/{cam}")
                if ci is not None:
                    ep["images"][cam] = ci
    if "annotations" in g:
        ag = g["annotations"]
        if "boxes_xyxy_px" in ag:
            ep["boxes"] = int(ag["boxes_xyxy_px"].shape[0])
            names = json_attr(ag.attrs, "class_names", [])
            if "boxes_class" in ag and isinstance(names, list):
                cls = _int_codes(ag["boxes_class"], path, f"{base}/annotations/boxes_class")
                vals, cnt = np.unique(cls, return_counts=True)
                ep["box_classes"] = {(str(names[v]) if 0 <= v < len(names) else str(v)): int(c)
                                     for v, c in zip(vals.tolist(), cnt.tolist())}
        if "keypoints_px" in ag:
            kp = ag["keypoints_px"]
            ep["keypoints"] = int(kp.shape[0] * kp.shape[1]) if kp.ndim == 3 else 0
            ep["keypoint_names"] = json_attr(ag.attrs, "keypoint_names", [])
    return ep


def info(path: str | Path) -> dict[str, Any]:
    """Summarise a surgkit file.

    Keys: ``path``, ``size_bytes``, ``format_version``, ``source_kind``, ``attrs``,
    ``episodes`` (list of dicts with ``id``, ``frames``, ``duration_s``, ``rate_hz``,
    ``measured_rate_hz``, ``attrs``, ``streams`` {name: shape, dtype, unit, columns,
    min, max per column}, ``label_counts`` {label_stream: {label_name: frames}},
    ``unlabelled`` {label_stream: frames}, ``images`` {camera: count, kind, sizes,
    encodings, depth, depth_unit_m, geometry (K, fx, fy, cx, cy, distortion, ...) or None},
    ``boxes``, ``keypoints``), totals ``n_episodes``, ``frames``, ``duration_s``,
    ``images``, ``boxes``, ``keypoints``, aggregated ``label_counts``, ``streams``
    and ``cameras``, and ``splits`` {name: [episode ids]}.
    """
    where: list[str | None] = [None]

    def each(f: SurgFile):
        for eid in f.episode_ids():
            where[0] = f"episodes/{eid}"
            yield episode_info(f, eid)
        where[0] = "mask"

    with SurgFile(path) as f, layout_errors(path, lambda: where[0]):
        p = f.path
        episodes = list(each(f))
        splits = {name: f.split(name) for name in f.splits()}
        out: dict[str, Any] = {
            "path": str(p),
            "size_bytes": p.stat().st_size,
            "format_version": f.format_version,
            "source_kind": f.attrs.get("source_kind"),
            "attrs": _attrs(f.h5.attrs),
        }
    labels: dict[str, dict[str, int]] = {}
    streams: dict[str, dict[str, Any]] = {}
    cameras: dict[str, dict[str, Any]] = {}
    for ep in episodes:
        for s, counts in ep["label_counts"].items():
            tot = labels.setdefault(s, {})
            for k, v in counts.items():
                tot[k] = tot.get(k, 0) + v
        for s, si in ep["streams"].items():
            a = streams.setdefault(s, {"episodes": 0, "shape_tail": si["shape"][1:], "unit": si["unit"],
                                       "columns": si["columns"], "frames": 0, "min": None, "max": None})
            a["episodes"] += 1
            a["frames"] += si["shape"][0] if si["shape"] else 0
            for key, fn in (("min", min), ("max", max)):
                if not si[key]:
                    continue
                if a[key] is None or len(a[key]) != len(si[key]):
                    a[key] = list(si[key])
                else:
                    a[key] = [x if y is None else y if x is None else fn(x, y) for x, y in zip(a[key], si[key])]
        for cam, ci in ep["images"].items():
            c = cameras.setdefault(cam, {"count": 0, "sizes": {}, "depth": False, "kind": ci["kind"],
                                         "encodings": {}, "geometry": ci["geometry"]})
            c["count"] += ci["count"]
            c["depth"] = c["depth"] or ci["depth"]
            if c["kind"] != ci["kind"]:
                c["kind"] = "mixed"
            if c["geometry"] is None:
                c["geometry"] = ci["geometry"]
            for k, v in ci["encodings"].items():
                c["encodings"][k] = c["encodings"].get(k, 0) + v
            for sz in ci["sizes"]:
                key = f"{sz['h']}x{sz['w']}"
                c["sizes"][key] = c["sizes"].get(key, 0) + sz["count"]
    for s, counts in labels.items():  # code order (G1, G2, ..., G11), not first-seen order
        order = next((ep["label_names"][s] for ep in episodes if s in ep["label_names"]), [])
        rank = {k: i for i, k in enumerate(order)}
        labels[s] = dict(sorted(counts.items(), key=lambda kv: rank.get(kv[0], len(rank))))
    out.update({
        "n_episodes": len(episodes),
        "frames": int(sum(e["frames"] for e in episodes)),
        "duration_s": float(sum(e["duration_s"] for e in episodes)),
        "images": int(sum(c["count"] for c in cameras.values())),
        "boxes": int(sum(e["boxes"] for e in episodes)),
        "keypoints": int(sum(e["keypoints"] for e in episodes)),
        "label_counts": labels,
        "streams": streams,
        "cameras": cameras,
        "splits": splits,
        "episodes": episodes,
    })
    return out


# -- human output --------------------------------------------------------------------------------

def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _vec(vals: list | None, limit: int = 3) -> str:
    if not vals:
        return "-"
    s = ", ".join(_fmt(v) for v in vals[:limit])
    return s + (f", … (+{len(vals) - limit})" if len(vals) > limit else "")


def render(d: dict[str, Any], console: Any = None, max_rows: int = 25) -> None:
    """Print :func:`info`'s dict as a compact rich tree of tables (to stdout by default)."""
    from rich.console import Console
    from rich.table import Table
    from rich.tree import Tree

    if console is None:
        console = Console()
        if not console.is_terminal:
            console = Console(width=120)  # piped output: wide enough that the tables do not wrap
    mb = d["size_bytes"] / 1e6
    root = Tree(f"[bold]{d['path']}[/]  format v{d['format_version']}, source {d['source_kind']}, {mb:.1f} MB: "
                f"{d['n_episodes']} episodes, {d['frames']} frames, {d['duration_s']:.1f} s, "
                f"{d['images']} images, {d['boxes']} boxes")

    eps = d["episodes"]
    t = Table(box=None, pad_edge=False, show_edge=False, header_style="bold")
    for col in ("id", "user", "trial", "frames", "duration_s", "rate_hz", "labelled", "images"):
        t.add_column(col, justify="right" if col in ("frames", "duration_s", "rate_hz", "images") else "left")
    for ep in eps[:max_rows]:
        lab = " ".join(f"{ep['frames'] - ep['unlabelled'].get(s, 0)}/{ep['frames']}" for s in ep["label_counts"])
        t.add_row(ep["id"], _fmt(ep["attrs"].get("user")), _fmt(ep["attrs"].get("trial")), str(ep["frames"]),
                  f"{ep['duration_s']:.2f}", _fmt(ep["rate_hz"]), lab or "-",
                  str(sum(c["count"] for c in ep["images"].values())))
    node = root.add(f"[bold]episodes[/] ({len(eps)})")
    node.add(t)
    if len(eps) > max_rows:
        node.add(f"… {len(eps) - max_rows} more (use --json for all)")

    if d["streams"]:
        st = Table(box=None, pad_edge=False, show_edge=False, header_style="bold")
        for col in ("stream", "shape", "unit", "min", "max"):
            st.add_column(col)
        for name, s in d["streams"].items():
            shape = "(N" + "".join(f", {x}" for x in s["shape_tail"]) + ")"
            st.add_row(name, shape, _fmt(s["unit"]), _vec(s["min"]), _vec(s["max"]))
        root.add(f"[bold]streams[/] ({len(d['streams'])}, ranges over all episodes)").add(st)

    if d["label_counts"]:
        lt = Table(box=None, pad_edge=False, show_edge=False, header_style="bold")
        lt.add_column("labels")
        lt.add_column("frames per label")
        for name, counts in d["label_counts"].items():
            unl = sum(ep["unlabelled"].get(name, 0) for ep in eps)
            parts = [f"{k} {v}" for k, v in counts.items()] + ([f"unlabelled {unl}"] if unl else [])
            lt.add_row(name, ", ".join(parts))
        root.add("[bold]labels[/]").add(lt)

    if d["cameras"]:
        it = Table(box=None, pad_edge=False, show_edge=False, header_style="bold")
        for col in ("camera", "kind", "images", "encoding", "depth", "sizes (HxW: count)", "K (fx fy cx cy, px)"):
            it.add_column(col)
        for cam, c in d["cameras"].items():
            sizes = sorted(c["sizes"].items(), key=lambda kv: -kv[1])
            txt = ", ".join(f"{k}: {v}" for k, v in sizes[:4]) + (f", … (+{len(sizes) - 4})" if len(sizes) > 4 else "")
            enc = ", ".join(f"{k} {v}" for k, v in c.get("encodings", {}).items()) or "-"
            geo = c.get("geometry")
            k_txt = (" ".join(_fmt(geo[k]) for k in ("fx", "fy", "cx", "cy")) + f" @{geo['width_px']}x{geo['height_px']}"
                     if geo else "-")
            it.add_row(cam, str(c.get("kind", "-")), str(c["count"]), enc, "yes" if c["depth"] else "no", txt, k_txt)
        root.add(f"[bold]images[/] ({d['images']}, {d['boxes']} boxes, {d['keypoints']} keypoints)").add(it)

    sp = d["splits"]
    if sp:
        plain = {k: v for k, v in sp.items() if "/louo/" not in f"/{k}"}
        louo = sorted(k for k in sp if k not in plain)
        node = root.add(f"[bold]splits[/] ({len(sp)})")
        for k, v in plain.items():
            node.add(f"{k}: {len(v)} episodes")
        if louo:
            users = sorted({k.split("/")[-2] for k in louo})
            node.add(f"louo folds for {len(users)} users: {', '.join(users[:12])}{' …' if len(users) > 12 else ''}")
    else:
        root.add("[bold]splits[/]: none (make some with `surgkit data split`)")
    console.print(root)
