"""Episodes in memory: the dataclasses every reader builds and the writer stores, and their id checks."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.data.camera_model import CameraGeometry

UNLABELLED = -1


@dataclass
class ImageStream:
    """Still images from one camera, to write or as read.

    A writer gives each image either as its encoded bytes (``encoded``: PNG or JPEG, stored
    byte-identical) or as pixels (``rgb``: an (M, H, W, 3) uint8 array or a sequence of
    (H, W, 3) arrays, each at its own size), which are encoded as ``image_encoding`` (PNG by
    default, JPEG at ``jpeg_quality``).  When ``rgb`` is one padded array, ``size_hw`` gives
    each image's valid top-left region and only that region is stored.

    :meth:`SurgFile.load_episode` fills ``rgb``, ``encoded`` and ``depth_m`` with lazy
    sequences that decode one image per index (``im.rgb[i]``), so loading an episode never
    decodes every image at once.

    :param depth_m: (M, H, W) float metres, or a sequence of (H, W); 0 = no depth.
    :param frame_index: (M,) row of the episode's ``time_s`` per image, -1 if none.
    :param time_s: (M,) image time in seconds.
    :param size_hw: (M, 2) (height, width) of each image.
    :param files: source file name of each image.
    :param encoding: per-image encoding of ``encoded`` (default: read from the bytes).
    :param geometry: the camera's :class:`~surgkit.data.camera_model.CameraGeometry`.
    :param kind: ``stills`` (or ``video`` / ``dense`` as read from a file).
    """

    rgb: Any = None
    depth_m: Any = None
    frame_index: np.ndarray | None = None
    time_s: np.ndarray | None = None
    size_hw: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    files: list[str] | None = None
    encoded: Sequence[bytes] | None = None
    encoding: Sequence[str] | None = None
    geometry: CameraGeometry | None = None
    image_encoding: str = "png"
    jpeg_quality: int | None = None
    kind: str = "stills"

    @property
    def n(self) -> int:
        """Number of images."""
        if self.encoded is not None:
            return len(self.encoded)
        return len(self.rgb) if self.rgb is not None else 0


@dataclass
class Annotations:
    """Boxes and keypoints on the frames of one camera."""

    camera: str = "main"
    boxes_xyxy_px: np.ndarray | None = None  # (B, 4) float32
    boxes_frame: np.ndarray | None = None  # (B,) int64 image index
    boxes_class: np.ndarray | None = None  # (B,) int16 index into class_names
    class_names: list[str] = field(default_factory=list)
    keypoints_px: np.ndarray | None = None  # (M, K, 2)
    keypoints_visible: np.ndarray | None = None  # (M, K) int8 (0 absent, 1 occluded, 2 visible)
    keypoint_names: list[str] = field(default_factory=list)


@dataclass
class Episode:
    """One recording: named streams on a time axis, plus optional labels, images, annotations.

    :param id: episode id, unique in its file (an HDF5-safe name, no ``/``).
    :param time_s: (N,) strictly increasing time in seconds.
    :param streams: name -> (N,) or (N, D) float array, SI units.
    :param stream_attrs: name -> {"unit": ..., "columns": [...]}.
    :param labels: name -> (N,) integer codes, -1 for unlabelled.
    :param label_names: name -> list of label names (code i is names[i]).
    :param attrs: user, trial, source_file, rate_hz, frame, operator, task, ...
    """

    id: str
    time_s: np.ndarray
    streams: dict[str, np.ndarray] = field(default_factory=dict)
    stream_attrs: dict[str, dict[str, Any]] = field(default_factory=dict)
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    label_names: dict[str, list[str]] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)
    images: dict[str, ImageStream] = field(default_factory=dict)
    annotations: Annotations | None = None

    @property
    def n(self) -> int:
        return int(len(self.time_s))

    def stream(self, name: str) -> np.ndarray:
        try:
            return self.streams[name]
        except KeyError:
            raise SurgkitError(
                f"episode has no stream {name!r}; it has {sorted(self.streams)}",
                path=self.attrs.get("source_file", self.id), field=name,
            ) from None


def check_episode_id(eid: str) -> str:
    if not eid or "/" in eid or eid in (".", ".."):
        raise SurgkitError(f"invalid episode id {eid!r} (must be non-empty, without '/')")
    return eid


def duplicate_ids(pairs: Iterable[tuple[str, Any]]) -> dict[str, list[Any]]:
    """Episode ids given more than once, each with every source that gives it (in input order).

    :param pairs: ``(episode id, source)`` for every episode, the source being e.g. its input file.
    """
    sources: dict[str, list[Any]] = {}
    for eid, src in pairs:
        sources.setdefault(eid, []).append(src)
    return {eid: src for eid, src in sources.items() if len(src) > 1}


def check_unique_ids(episodes: Iterable[Episode], sources: Sequence[Any] | None = None,
                     hint: str = "rename one file") -> list[Episode]:
    """``episodes`` as a list, after checking that no two share an id (before any file is written).

    :param sources: where each episode came from (default its ``source_file`` attribute).
    :param hint: what the user can do about a clash, appended to the message.
    :raises SurgkitError: naming the id, both sources and the hint.
    """
    eps = list(episodes)
    srcs = list(sources) if sources is not None else [ep.attrs.get("source_file") for ep in eps]
    dup = duplicate_ids((ep.id, src) for ep, src in zip(eps, srcs))
    if dup:
        eid, (first, second, *_) = next(iter(dup.items()))
        raise SurgkitError(f"episode id {eid!r} also comes from {first}; {hint}", path=second)
    return eps
