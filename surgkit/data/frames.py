"""Export decoded images of one camera as lossless PNG files (``surgkit data frames``).

Video frames are decoded from the stored stream (:class:`surgkit.data.video_store.VideoReader`),
stills and version-1 frames through :meth:`SurgFile.image`.  No overlay is drawn: the PNG's
pixels are exactly what a reader of the file gets.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path, check_output
from surgkit.data.h5io import layout_errors


def parse_indices(text: str, n: int, *, field: str = "--index") -> list[int]:
    """``"0,10,99"`` or ranges ``"0:100:10"`` (start:stop[:step], stop excluded) -> frame indices.

    Negative indices count from the end, as in Python.  Every index must be in range.
    """
    out: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        try:
            if ":" in part:
                bits = [int(b) if b.strip() else None for b in part.split(":")]
                if len(bits) > 3:
                    raise ValueError
                out.extend(range(n)[slice(*bits)])
                continue
            i = int(part)
        except ValueError:
            raise SurgkitError(f"expected integers or start:stop[:step] separated by commas, got {part!r}",
                               field=field) from None
        if not -n <= i < n:
            raise SurgkitError(f"frame {i} out of range: the camera has {n} frames (0..{n - 1})", field=field)
        out.append(i % n)
    if not out:
        raise SurgkitError("no frame index given", field=field)
    return out


def export_frames(path: str | Path, episode: str, index: str | Sequence[int], out_dir: str | Path, *,
                  camera: str | None = None, force: bool = False, digits: int = 6) -> dict[str, Any]:
    """Write the frames ``index`` of ``camera`` in ``episode`` as ``<out_dir>/<index>.png`` (zero-padded).

    :param index: indices (decode order of the camera's stream), or text for :func:`parse_indices`.
    :param camera: camera name; default the first one stored.
    :param force: overwrite PNGs that already exist (checked for all before any is written).
    :returns: ``{"file", "episode", "camera", "kind", "frames", "written": [paths]}``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SurgkitError("output must be a folder", path=out_dir, field="-o")
    made_dir = not out_dir.exists()
    created: list[Path] = []
    try:
        with layout_errors(path, lambda: f"episodes/{episode}"):
            r = _export(path, episode, index, out_dir, camera, force, digits, created)
    except BaseException:
        # all frames or none: a frame that fails to decode takes back the new PNGs written before it
        for p in created:
            p.unlink(missing_ok=True)
        if made_dir and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise
    return r


def _export(path, episode, index, out_dir: Path, camera, force: bool, digits: int,
            created: list[Path]) -> dict[str, Any]:
    from surgkit.data.readers.video import import_cv2
    from surgkit.data.surgfile import SurgFile

    cv2 = import_cv2()
    with SurgFile(path) as f:
        cams = f.cameras(episode)
        if not cams:
            raise SurgkitError(f"episode {episode!r} has no images", path=path, field="--episode")
        cam = camera if camera is not None else cams[0]
        if cam not in cams:
            raise SurgkitError(f"episode {episode!r} has no camera {cam!r}; it has {cams}", path=path,
                               field="--camera")
        ig = f.camera_group(episode, cam)
        kind = str(ig.attrs.get("kind", "dense"))
        if kind == "video":
            from surgkit.data.video_store import VideoReader

            reader = VideoReader(ig)
            n, get = reader.n, reader.frame
        else:
            n = f.n_images(episode, cam)
            get = lambda i: f.image(episode, cam, i)  # noqa: E731
        idx = parse_indices(index, n) if isinstance(index, str) else parse_indices(",".join(map(str, index)), n)
        names = {i: out_dir / f"{i:0{digits}d}.png" for i in idx}
        for p in names.values():
            check_output(p, force)  # refuse before decoding anything
        written = []
        for i in sorted(set(idx)):  # ascending: a video decodes forward instead of seeking back
            rgb = np.ascontiguousarray(get(i))
            if not names[i].exists():
                created.append(names[i])
            with atomic_path(names[i], force=force) as tmp:
                ok, buf = cv2.imencode(".png", rgb[..., ::-1])  # PNG is lossless; OpenCV wants BGR
                if not ok:
                    raise SurgkitError("PNG encoding failed", path=names[i])
                Path(tmp).write_bytes(buf.tobytes())
            written.append(str(names[i]))
    return {"file": str(path), "episode": episode, "camera": cam, "kind": kind, "frames": sorted(set(idx)),
            "written": written}
