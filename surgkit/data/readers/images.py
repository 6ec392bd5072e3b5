"""Read a folder of images with COCO, Pascal VOC or keypoint-CSV labels into one episode.

The folder becomes one episode (id ``images`` unless given) whose images are the files in
name order (``.jpg .jpeg .png .bmp .tif .tiff .webp``), camera ``main``, format version 2:

* A JPEG or PNG file is **stored byte-identical** (its bytes are the ``encoded`` entry), at its
  own size; other formats (BMP, TIFF, WebP) are decoded and stored as PNG, losslessly.  A
  decoded image is RGB, exactly as ``cv2.imread`` and a BGR -> RGB conversion give it.
* Sizes come from each file's header (Pillow reads only the header, with the EXIF
  orientation that OpenCV applies); a file declaring more than
  :data:`~surgkit.data.image_codec.MAX_IMAGE_PIXELS` pixels is refused before it is decoded
  (a decompression bomb).  Each image is decoded once while it is written, to refuse a
  corrupt file and check its size; nothing else is kept, so memory does not grow with the
  number of images.
* With ``size=(W, H)`` every image is resized (and re-encoded as PNG) and boxes and
  keypoints are scaled with it; ``source_size_hw`` keeps the original sizes.
* A file (image, depth map, VOC XML) whose path or symbolic link resolves outside its folder is
  refused (:func:`surgkit.core.paths.inside`).

Labels (parsed in :mod:`surgkit.data.readers.image_labels`):

* ``coco``: one JSON file (``images``, ``annotations`` with ``bbox`` = x, y, w, h
  in px, ``categories``).  Images are matched by ``file_name`` (then by base name).
* ``voc``: one XML file per image (``<object><name>``, ``<bndbox>`` with 1-based
  inclusive pixel corners), matched by file stem.  Boxes are converted to 0-based
  corner coordinates: ``x0 = xmin - 1``, ``x1 = xmax`` (so a box may reach the
  image width).
* ``keypoints``: a CSV ``file,x,y,visible`` (optional ``name`` column), one row per
  point; the k-th row of a file is keypoint k.  ``visible`` 0/1 is stored as
  0 (absent) / 2 (visible); a file that uses 2 is read with COCO's meaning
  (0 absent, 1 occluded, 2 visible).
* ``none``: images only.

Depth (optional): files in ``depth_dir`` with the image's stem, either a 16-bit
PNG in millimetres or a ``.npy`` array in metres; stored as 16-bit PNG in 0.1 mm
(:func:`~surgkit.data.image_codec.encode_depth`: a depth above 6.5535 m is refused).
A depth of 0 means "no measurement".

Boxes that stick out of their image by up to half a pixel are clipped (rounding
in annotation tools); anything larger is an error naming the file and box.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.paths import inside
from surgkit.core.parsing import parse_size
from surgkit.data.format import Annotations, Episode, ImageStream
from surgkit.data.image_codec import (MAX_IMAGE_PIXELS, decode_image, encode_image, header_size_hw, imdecode,
                                     sniff_encoding)
from surgkit.data.readers.image_labels import Boxes, read_coco, read_keypoints, read_voc, voc_dir

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
LABEL_KINDS = ("coco", "voc", "keypoints", "none")


def list_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` in name order; a link to a file outside the folder is refused."""
    if not folder.exists():
        raise SurgkitError("no such folder", path=folder)
    if not folder.is_dir():
        raise SurgkitError("is not a folder of images", path=folder)
    root = folder.resolve()
    files = []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in IMAGE_EXTS or not p.is_file():
            continue
        inside(root, p)
        files.append(p)
    if not files:
        raise SurgkitError(f"no image files ({', '.join(sorted(IMAGE_EXTS))})", path=folder)
    return files


def read_depth(path: Path, hw: tuple[int, int], allow_nan: bool) -> np.ndarray:
    """Depth in metres (H, W) float32 from a 16-bit PNG in mm or a .npy in m."""
    import cv2

    if path.suffix.lower() == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except Exception as e:
            raise SurgkitError(f"cannot read depth array ({e.__class__.__name__})", path=path) from None
        if not isinstance(d, np.ndarray) or d.dtype.kind not in "fiu":
            raise SurgkitError(f"depth array must hold real numbers (m), got {getattr(d, 'dtype', type(d).__name__)}",
                               path=path, field="dtype")
        big = np.abs(d.astype(np.float64)) > np.finfo(np.float32).max  # would become inf as float32
        if big.any():
            i = np.unravel_index(int(np.argmax(big)), d.shape)
            raise SurgkitError(f"depth {float(d[i]):g} m is out of range", path=path, field=f"index {tuple(map(int, i))}")
        d = np.asarray(d, dtype=np.float32)
        if d.ndim == 3 and d.shape[2] == 1:
            d = d[:, :, 0]
    else:
        data = np.fromfile(str(path), dtype=np.uint8)
        d = imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        if d is None:
            raise SurgkitError("cannot decode depth image", path=path)
        if d.dtype != np.uint16 or d.ndim != 2:
            raise SurgkitError(f"depth PNG must be 16-bit single-channel (mm), got {d.dtype} {d.shape}", path=path)
        d = d.astype(np.float32) / 1000.0  # mm -> m
    if d.ndim != 2 or d.shape != hw:
        raise SurgkitError(f"depth has shape {d.shape}, the image is {hw}", path=path, field="shape")
    bad = ~np.isfinite(d)
    if bad.any():
        if not allow_nan:
            r, c = np.argwhere(bad)[0]
            raise SurgkitError(f"{int(bad.sum())} non-finite depth values; pass --allow-nan to store them as 0",
                               path=path, field=f"pixel ({int(r)}, {int(c)})")
        d = np.where(bad, 0.0, d).astype(np.float32)
    if (d < 0).any():
        r, c = np.argwhere(d < 0)[0]
        raise SurgkitError(f"negative depth {float(d[r, c]):g} m", path=path, field=f"pixel ({int(r)}, {int(c)})")
    return d


def find_depth(depth_dir: Path, stem: str) -> Path | None:
    for ext in (".png", ".npy", ".PNG", ".NPY"):
        p = depth_dir / f"{stem}{ext}"
        if p.exists():
            inside(depth_dir, p)
            return p
    return None


class FolderImages(Sequence):
    """The bytes to store for each image of a folder, one file read (and decoded to check it) per index.

    JPEG and PNG bytes are returned as they are; other formats, and every image when
    ``resize_wh`` is given, are decoded and returned PNG-encoded.

    :param sizes: each image's (height, width) from its header.
    :param resize_wh: resize every image to this (width, height).
    """

    def __init__(self, files: Sequence[Path], sizes: Sequence[tuple[int, int]],
                 resize_wh: tuple[int, int] | None = None):
        self.files, self.source_sizes, self.resize_wh = list(files), list(sizes), resize_wh

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> bytes:
        path = self.files[i]
        data = path.read_bytes()
        if not data:
            raise SurgkitError("image file is empty", path=path)
        rgb = decode_image(data, where=path)
        if tuple(rgb.shape[:2]) != tuple(self.source_sizes[i]):
            h, w = self.source_sizes[i]
            raise SurgkitError(f"decodes to {rgb.shape[1]}x{rgb.shape[0]} px but its header says {w}x{h}", path=path,
                               field="size")
        if self.resize_wh is None:
            return data if sniff_encoding(data) is not None else encode_image(rgb, "png")
        import cv2

        tw, th = self.resize_wh
        h, w = rgb.shape[:2]
        interp = cv2.INTER_AREA if (tw < w or th < h) else cv2.INTER_LINEAR
        return encode_image(cv2.resize(rgb, (tw, th), interpolation=interp), "png")

    def __iter__(self) -> Iterator[bytes]:
        for i in range(len(self)):
            yield self[i]


class FolderDepth(Sequence):
    """Each image's depth map in metres, read from ``depth_dir`` per index (resized with the image)."""

    def __init__(self, depth_files: Sequence[Path], sizes: Sequence[tuple[int, int]], allow_nan: bool,
                 resize_wh: tuple[int, int] | None = None):
        self.files, self.sizes, self.allow_nan, self.resize_wh = list(depth_files), list(sizes), allow_nan, resize_wh

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> np.ndarray:
        d = read_depth(self.files[i], self.sizes[i], self.allow_nan)
        if self.resize_wh is None:
            return d
        import cv2

        # nearest: averaging depth across an object edge invents surfaces
        return cv2.resize(d, self.resize_wh, interpolation=cv2.INTER_NEAREST)

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]


def read_images(folder: str | Path, labels: str = "none", *, ann: str | Path | None = None,
                depth_dir: str | Path | None = None, size: str | tuple[int, int] | None = None,
                classes: Sequence[str] | None = None, episode_id: str = "images",
                allow_nan: bool = False, max_pixels: int = MAX_IMAGE_PIXELS) -> Episode:
    """Read a labelled image folder as one :class:`Episode` (camera ``main``), without its pixels.

    Annotations are parsed and checked now, against each image's header size; the images'
    ``encoded`` bytes and ``depth_m`` are :class:`FolderImages` / :class:`FolderDepth`
    sequences that read one file per index, so writing the episode streams the folder.

    :param labels: ``coco``, ``voc``, ``keypoints`` or ``none``.
    :param ann: the COCO JSON / VOC folder (or file) / keypoint CSV.  Defaults:
        ``<folder>/annotations.json``, XMLs next to the images or in
        ``../Annotations``, ``<folder>/keypoints.csv``.
    :param size: ``"WxH"`` to resize every image (boxes and keypoints are scaled);
        otherwise every image keeps its own size.
    :param classes: fixed class list; any other class name is an error.
    :param max_pixels: refuse an image whose header declares more pixels than this.
    """
    folder = Path(folder)
    if labels not in LABEL_KINDS:
        raise SurgkitError(f"unknown label format {labels!r}; expected one of {list(LABEL_KINDS)}", field="--labels")
    files = list_images(folder)
    ann_p = Path(ann) if ann is not None else None
    if labels == "coco" and ann_p is None:
        ann_p = folder / "annotations.json"
    if labels == "keypoints" and ann_p is None:
        ann_p = folder / "keypoints.csv"
    if labels in ("coco", "keypoints") and not ann_p.exists():  # type: ignore[union-attr]
        raise SurgkitError("annotation file not found (pass --ann)", path=ann_p, field="--ann")
    wh = parse_size(size)
    if wh is not None and wh[0] * wh[1] > max_pixels:  # the resize would allocate it for every image
        raise SurgkitError(f"{wh[0]}x{wh[1]} px is above the {max_pixels / 1e6:.0f} Mpx limit per image", field="--size")
    dd = Path(depth_dir) if depth_dir is not None else None
    if dd is not None and not dd.is_dir():
        raise SurgkitError("depth folder not found", path=dd, field="--depth-dir")

    from surgkit.core.progress import track

    sizes = [header_size_hw(f, f, max_pixels) for f in track(files, description="reading image headers")]
    depth = None
    if dd is not None:
        dfiles = []
        for f in files:
            dp = find_depth(dd, f.stem)
            if dp is None:
                raise SurgkitError(f"no depth file {f.stem}.png or {f.stem}.npy for image {f.name}", path=dd)
            dfiles.append(dp)
        depth = FolderDepth(dfiles, sizes, allow_nan, wh)

    fixed = bool(classes)
    cls_list = list(classes or [])
    boxes = Boxes()
    kp = vis = None
    kp_names: list[str] = []
    if labels == "coco":
        boxes = read_coco(ann_p, files, folder, sizes, cls_list, fixed)  # type: ignore[arg-type]
    elif labels == "voc":
        boxes = read_voc(voc_dir(folder, ann_p), files, sizes, cls_list, fixed)
    elif labels == "keypoints":
        kp, vis, kp_names = read_keypoints(ann_p, files, sizes, allow_nan)  # type: ignore[arg-type]

    m = len(files)
    xyxy = np.asarray(boxes.xyxy, dtype=np.float64).reshape(-1, 4)
    bframe = np.asarray(boxes.frame, dtype=np.int64)
    attrs: dict[str, Any] = {"color": "RGB", "label_format": labels, "layout": "native"}
    if wh is not None:
        tw, th = wh
        sx = np.array([tw / s[1] for s in sizes])
        sy = np.array([th / s[0] for s in sizes])
        if len(xyxy):
            xyxy = xyxy * np.stack([sx[bframe], sy[bframe], sx[bframe], sy[bframe]], 1)
        if kp is not None:
            kp = (kp * np.stack([sx, sy], 1)[:, None, :]).astype(np.float32)
        size_hw = np.tile([th, tw], (m, 1))
        attrs.update({"layout": "resized", "resized_to_wh": [tw, th]})
    else:
        size_hw = np.asarray(sizes, dtype=np.int32).reshape(m, 2)
    ims = ImageStream(encoded=FolderImages(files, sizes, wh), depth_m=depth,
                      frame_index=np.arange(m, dtype=np.int64), time_s=np.arange(m, dtype=np.float64),
                      size_hw=size_hw, attrs=attrs, files=[str(f.relative_to(folder)) for f in files])
    a = Annotations(camera="main")
    if labels in ("coco", "voc"):
        a.boxes_xyxy_px = xyxy.astype(np.float32)
        a.boxes_frame = bframe
        a.boxes_class = np.asarray(boxes.cls, dtype=np.int16)
        a.class_names = cls_list
    if kp is not None:
        a.keypoints_px = kp
        a.keypoints_visible = vis
        a.keypoint_names = kp_names
    # an image folder has no clock: time_s is the image index and rate_hz 0 says "no regular clock"
    ep_attrs = {"user": "", "trial": "", "source_file": str(folder), "rate_hz": 0.0, "frame": "image",
                "source_kind": "images", "label_format": labels, "time_is_index": True,
                "n_images": m, "n_boxes": int(len(xyxy))}
    if ann_p is not None and labels != "none":
        ep_attrs["annotation_source"] = str(ann_p) if labels != "voc" else str(voc_dir(folder, ann_p))
    return Episode(id=episode_id, time_s=np.arange(m, dtype=np.float64), attrs=ep_attrs,
                   images={"main": ims}, annotations=a if labels != "none" else None)


def ingest_images(folder: str | Path, out: str | Path, labels: str = "none", *, force: bool = False,
                  **kw: Any) -> dict:
    """Read an image folder (see :func:`read_images`) and write it to ``out`` atomically, image by image."""
    from dataclasses import replace

    from surgkit.core.fileio import check_output
    from surgkit.core.progress import track
    from surgkit.data.format import FileWriter
    from surgkit.data.image_store import ImageWriter

    check_output(out, force)
    ep = read_images(folder, labels, **kw)
    im = ep.images["main"]
    enc: FolderImages = im.encoded  # type: ignore[assignment]
    with FileWriter(out, "images", force=force) as w:
        g = w.add_episode(replace(ep, images={}))
        iw = ImageWriter(g, "main", attrs=im.attrs)
        for i in track(range(im.n), description="storing images"):
            iw.add(data=enc[i], size_hw=tuple(im.size_hw[i]), depth_m=im.depth_m[i] if im.depth_m is not None else None,
                   file=im.files[i], frame_index=i, time_s=float(i), where=enc.files[i],  # type: ignore[index]
                   depth_where=im.depth_m.files[i] if im.depth_m is not None else None)
        ig = iw.finish()
        if enc.resize_wh is not None:
            ig.create_dataset("source_size_hw", data=np.asarray(enc.source_sizes, dtype=np.int32).reshape(-1, 2))
        kinds, counts = np.unique([str(e.decode() if isinstance(e, bytes) else e) for e in ig["encoding"][()]],
                                  return_counts=True)
    sizes = np.asarray(im.size_hw).reshape(-1, 2)
    n_kp = int((ep.annotations.keypoints_visible > 0).sum()) if ep.annotations is not None and \
        ep.annotations.keypoints_visible is not None else 0
    return {"id": ep.id, "images": im.n, "stored_hw": [int(sizes[:, 0].max()), int(sizes[:, 1].max())],
            "sizes": len({tuple(s) for s in sizes.tolist()}), "boxes": ep.attrs["n_boxes"],
            "classes": ep.annotations.class_names if ep.annotations else [],
            "keypoints_labelled": n_kp, "depth": im.depth_m is not None,
            "encodings": {str(k): int(c) for k, c in zip(kinds, counts)}}
