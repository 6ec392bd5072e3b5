"""Encoding and decoding one image or depth map: PNG/JPEG bytes <-> RGB arrays, 16-bit depth PNGs.

Decoding matches ``cv2.imread`` exactly (``cv2.imdecode`` with ``IMREAD_COLOR``, then BGR ->
RGB); header sizes come from Pillow, which reads only the header, so a decompression bomb is
refused before any pixel is decoded.
"""
from __future__ import annotations

import io
import os
from typing import Any

import numpy as np

from surgkit.core.errors import SurgkitError

ENCODINGS = ("png", "jpeg")
# 16-bit depth in 0.1 mm: 6.5535 m of range at +-0.05 mm, ample for endoscopes and table-top scenes.
DEPTH_UNIT_M = 1e-4
DEPTH_MAX_M = 65535 * DEPTH_UNIT_M
# An image declaring more pixels than this is refused before it is decoded (a decompression bomb):
# 100 Mpx is 300 MB of RGB, ~10x the largest surgical or COCO frame.
MAX_IMAGE_PIXELS = 100_000_000
DEFAULT_JPEG_QUALITY = 95
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def _cv2():
    # libpng / libjpeg warnings on stderr would break the one-line error rule
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    import cv2

    return cv2


def imdecode(buf: np.ndarray, flags: int) -> np.ndarray | None:
    """``cv2.imdecode`` with libpng's and libjpeg's messages kept off stderr.

    Those libraries print ("libpng error: IDAT: incorrect data check", "Corrupt JPEG data: ...")
    straight to file descriptor 2, which ``OPENCV_LOG_LEVEL`` does not reach, so a corrupt image
    would add a second line to the one-line error (or a stray line to a successful ingest).  The
    decoder's verdict (an image or None) is what counts, so fd 2 points at /dev/null meanwhile.
    """
    cv2 = _cv2()
    import sys

    try:
        sys.stderr.flush()
    except (AttributeError, ValueError, OSError):
        pass
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        return cv2.imdecode(buf, flags)
    except cv2.error:  # e.g. a header declaring a width above OpenCV's limit: not decodable either
        return None
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def sniff_encoding(data: bytes | np.ndarray) -> str | None:
    """``"png"`` or ``"jpeg"`` from the first bytes of an encoded image, None for anything else."""
    head = bytes(memoryview(data)[:8]) if not isinstance(data, np.ndarray) else data[:8].tobytes()
    if head.startswith(_PNG_MAGIC):
        return "png"
    if head.startswith(_JPEG_MAGIC):
        return "jpeg"
    return None


def header_size_hw(src: Any, where: Any = None, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(height, width) of an encoded image as it decodes, read from its header only.

    The size includes the EXIF orientation, which ``cv2.imdecode`` and ``cv2.imread`` apply.

    :param src: a path or the encoded bytes.
    :param where: the file to name in errors.
    :param max_pixels: refuse a declared size above this many pixels (a decompression bomb).
    """
    import warnings

    from PIL import Image

    where = where if where is not None else (src if not isinstance(src, (bytes, bytearray, np.ndarray)) else None)
    fh = io.BytesIO(bytes(src)) if isinstance(src, (bytes, bytearray, np.ndarray)) else src
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's own bomb warning: our limit below decides
            saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                with Image.open(fh) as im:
                    w, h = im.size
                    # PNG's getexif() decodes the whole image to look for a late eXIf chunk: skip it
                    orient = (im.getexif().get(0x0112, 1) if im.format != "PNG" and w * h <= max_pixels else 1)
            finally:
                Image.MAX_IMAGE_PIXELS = saved
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        if (isinstance(fh, io.BytesIO) and not fh.getbuffer().nbytes) or _empty(where):
            raise SurgkitError("image file is empty", path=where) from None
        raise SurgkitError(f"cannot decode image (corrupt or not an image: {e.__class__.__name__})",
                           path=where) from None
    if w * h > max_pixels:
        raise SurgkitError(f"image declares {w}x{h} px ({w * h / 1e6:.0f} Mpx), above the {max_pixels / 1e6:.0f} Mpx "
                           f"limit (a decompression bomb?)", path=where, field="size")
    if w < 1 or h < 1:
        raise SurgkitError(f"image declares an empty size {w}x{h}", path=where, field="size")
    if orient in (5, 6, 7, 8):  # rotated by 90 degrees on decode
        w, h = h, w
    return int(h), int(w)


def _empty(where: Any) -> bool:
    try:
        return os.path.getsize(where) == 0
    except (OSError, TypeError):
        return False


def encode_image(rgb: np.ndarray, encoding: str = "png", quality: int | None = None) -> bytes:
    """Encode an RGB uint8 (H, W, 3) image (or (H, W) grey) as PNG (lossless) or JPEG.

    :param quality: JPEG quality 1-100 (default 95); not allowed for PNG.
    """
    cv2 = _cv2()
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or 0 in a.shape:
        raise SurgkitError(f"image must be uint8 (H, W, 3) RGB, got {a.dtype} {a.shape}", field="rgb")
    bgr = a[:, :, ::-1] if a.ndim == 3 else a  # OpenCV encodes BGR
    if encoding == "png":
        if quality is not None:
            raise SurgkitError("PNG is lossless: a quality applies to JPEG only", field="quality")
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr))
    elif encoding == "jpeg":
        q = DEFAULT_JPEG_QUALITY if quality is None else int(quality)
        if not 1 <= q <= 100:
            raise SurgkitError(f"JPEG quality must be in [1, 100], got {quality}", field="quality")
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, q])
    else:
        raise SurgkitError(f"unknown image encoding {encoding!r}; expected one of {list(ENCODINGS)}", field="encoding")
    if not ok:
        raise SurgkitError(f"OpenCV could not encode a {a.shape} image as {encoding}", field="encoding")
    return buf.tobytes()


def decode_image(data: bytes | np.ndarray, where: Any = None) -> np.ndarray:
    """Decode PNG or JPEG bytes to RGB uint8 (H, W, 3), exactly as ``cv2.imread`` (then BGR -> RGB)."""
    cv2 = _cv2()
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    img = imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise SurgkitError("cannot decode image (corrupt or not an image)", path=where)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_depth(depth_m: np.ndarray, unit_m: float = DEPTH_UNIT_M, where: Any = None) -> bytes:
    """Encode a depth map in metres as a 16-bit PNG of ``round(depth / unit_m)``; 0 means "no depth".

    The rule at the bound: a depth above ``65535 * unit_m`` is refused (never clipped), as are
    NaN/inf and negative values, each with the first bad pixel named.  A positive depth below half
    a unit is stored as 1 unit so that it does not become "no depth".
    """
    cv2 = _cv2()
    d = np.asarray(depth_m, dtype=np.float64)
    if d.ndim != 2 or 0 in d.shape:
        raise SurgkitError(f"depth must be (H, W), got shape {d.shape}", path=where, field="depth")
    bad = ~np.isfinite(d)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise SurgkitError(f"{int(bad.sum())} non-finite depth values (store 0 for no depth)", path=where,
                           field=f"pixel ({int(r)}, {int(c)})")
    if (d < 0).any():
        r, c = np.argwhere(d < 0)[0]
        raise SurgkitError(f"negative depth {d[r, c]:g} m", path=where, field=f"pixel ({int(r)}, {int(c)})")
    dmax = 65535 * unit_m
    if (d > dmax).any():
        r, c = np.argwhere(d > dmax)[0]
        raise SurgkitError(f"depth {d[r, c]:g} m is above the {dmax:g} m that 16 bits of {unit_m:g} m hold",
                           path=where, field=f"pixel ({int(r)}, {int(c)})")
    q = np.rint(d / unit_m)
    q[(q == 0) & (d > 0)] = 1
    ok, buf = cv2.imencode(".png", q.astype(np.uint16))
    if not ok:
        raise SurgkitError("OpenCV could not encode the depth map", path=where, field="depth")
    return buf.tobytes()


def decode_depth_units(data: bytes | np.ndarray, where: Any = None) -> np.ndarray:
    """Decode a stored depth PNG to its uint16 (H, W) units."""
    cv2 = _cv2()
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    d = imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if d is None or d.dtype != np.uint16 or d.ndim != 2:
        got = "nothing" if d is None else f"{d.dtype} {d.shape}"
        raise SurgkitError(f"depth entry is not a 16-bit single-channel PNG (decoded {got})", path=where,
                           field="depth")
    return d


def decode_depth(data: bytes | np.ndarray, unit_m: float, where: Any = None) -> np.ndarray:
    """Decode a stored depth PNG to float32 metres (0 = no depth)."""
    return (decode_depth_units(data, where).astype(np.float64) * unit_m).astype(np.float32)
