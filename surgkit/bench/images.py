"""Image loading benchmark: :class:`~surgkit.data.image_dataset.ImageDataset` through a torch
DataLoader, against decoding the same files with OpenCV, in one process.

Two sets are generated (seeded): small lossless renders (128x128 PNG, the detector's input) and
camera-sized photographs (640x480 JPEG at quality 90). Each is written to a folder, ingested
with ``ingest images`` (bytes kept as they are), then read back three ways, one right after the
other so the ratios hold on a noisy machine: ``cv2.imread`` of the files (the floor), and the
dataset through a DataLoader with 0 and with ``workers`` worker processes. The best of
``repeats`` passes counts (the first pass also pays the page cache and the workers' start).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

SETS = (("png_128", 128, 128, ".png"), ("jpeg_640x480", 640, 480, ".jpg"))


def _picture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A BGR test picture with the statistics of a photograph: smooth shading, edges and noise
    (flat or pure-noise images would make either codec look unrealistically cheap or dear)."""
    import cv2

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 17.0 + yy / 23.0)], -1) * 200
    img = base.astype(np.uint8)
    for _ in range(6):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(4, max(5, w // 4))), c, -1)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def write_folder(folder: Path, n: int, w: int, h: int, ext: str, seed: int) -> int:
    """``n`` pictures as files in ``folder``; returns their total bytes."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if ext == ".jpg" else []
    total = 0
    for i in range(n):
        p = folder / f"img{i:05d}{ext}"
        cv2.imwrite(str(p), _picture(rng, w, h), params)
        total += p.stat().st_size
    return total


def opencv_rate(files: Sequence[Path]) -> float:
    """Images/s of ``cv2.imread`` plus the BGR->RGB conversion every RGB consumer needs."""
    import cv2

    t0 = time.perf_counter()
    for p in files:
        cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return len(files) / (time.perf_counter() - t0)


def loader_rate(h5: Path, workers: int, batch_size: int = 16) -> float:
    """Images/s of a full pass of a DataLoader over the file's images."""
    from torch.utils.data import DataLoader

    from surgkit.data.image_dataset import ImageDataset, collate

    ds = ImageDataset(h5)
    dl = DataLoader(ds, batch_size=batch_size, num_workers=workers, collate_fn=collate,
                    persistent_workers=False, multiprocessing_context="fork" if workers else None)
    t0 = time.perf_counter()
    n = 0
    for imgs, _ in dl:
        n += len(imgs)
    return n / (time.perf_counter() - t0)


def bench_images(n_png: int = 512, n_jpeg: int = 128, workers: int = 2, repeats: int = 2,
                 seed: int = 0) -> dict[str, Any]:
    """Throughput of each set read three ways, with ratios to OpenCV (see the module docstring)."""
    import torch
    from torchvision import tv_tensors  # noqa: F401  (imported here so no timed pass pays for it)

    from surgkit.data.readers.images import ingest_images

    torch.set_num_threads(1)
    out: dict[str, Any] = {"workers": workers, "repeats": repeats, "seed": seed, "sets": {}}
    counts = {"png_128": n_png, "jpeg_640x480": n_jpeg}
    with tempfile.TemporaryDirectory(prefix="surgkit-bench-images-") as tmp:
        for k, (name, w, h, ext) in enumerate(SETS):
            folder = Path(tmp) / name
            src_bytes = write_folder(folder, counts[name], w, h, ext, seed + k)
            h5 = Path(tmp) / f"{name}.h5"
            ingest_images(folder, h5, force=True)
            files = sorted(folder.iterdir())
            cv = max(opencv_rate(files) for _ in range(repeats))
            rates = {f"loader_{nw}_workers": max(loader_rate(h5, nw) for _ in range(repeats))
                     for nw in sorted({0, workers})}
            out["sets"][name] = {
                "images": len(files), "width": w, "height": h, "source_bytes": src_bytes,
                "h5_bytes": h5.stat().st_size, "h5_vs_source_bytes": h5.stat().st_size / src_bytes,
                "opencv_images_per_s": cv, **{f"{k2}_images_per_s": v for k2, v in rates.items()},
                **{f"{k2}_vs_opencv": v / cv for k2, v in rates.items()},
            }
    return out
