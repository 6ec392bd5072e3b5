"""``surgkit data split``: named train/valid/test splits and leave-one-user-out folds.

Splits are lists of episode ids stored in the file under ``mask/`` (see
docs/FORMAT.md), so a checkpoint can name the split it was trained on and
anyone can re-create the exact same data.  Whole episodes are assigned, never
frames, so no recording straddles two splits.

Strategies (``by``):

- ``user``: whole users go to one split (ratios count users), so no surgeon is seen
  in both training and testing.  Also writes the leave-one-user-out folds
  ``louo/<user>/train`` and ``louo/<user>/test``.
- ``episode``: episodes are split within each user (stratified), so every split
  sees every user in about the given proportions.
- ``random``: episodes are shuffled together, ignoring users.
- ``image``: the images *inside* each image episode are split (an image folder is one episode),
  each episode on its own, so a 90/10 split of one folder works. These are stored as
  ``image_mask/<name>/<episode id>`` (k,) int64 image indices, read by :func:`image_split`.
"""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np

from surgkit.core.errors import SurgkitError
from surgkit.core.fileio import atomic_path
from surgkit.data.format import SurgFile, open_h5, read_attr, write_split

STRATEGIES = ("user", "episode", "random", "image")
LOUO = "louo"
IMAGE_MASK = "image_mask"


def parse_ratios(text: str | Sequence[float]) -> tuple[float, ...]:
    """Parse ``"0.7,0.2,0.1"`` (or ``"0.8,0.2"``) into ratios that sum to 1."""
    if isinstance(text, str):
        parts = [p.strip() for p in text.split(",") if p.strip()]
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            raise SurgkitError(f"ratios must be numbers like 0.7,0.2,0.1, got {text!r}", field="--ratios") from None
    else:
        vals = tuple(float(v) for v in text)
    if len(vals) not in (2, 3):
        raise SurgkitError(f"give 2 (train,test) or 3 (train,valid,test) ratios, got {len(vals)}", field="--ratios")
    if any(not np.isfinite(v) or v < 0 or v > 1 for v in vals):
        raise SurgkitError(f"each ratio must be in [0, 1], got {list(vals)}", field="--ratios")
    if abs(sum(vals) - 1.0) > 1e-6:
        raise SurgkitError(f"ratios must sum to 1, they sum to {sum(vals):.6g}", field="--ratios")
    if vals[0] == 0:
        raise SurgkitError("the train ratio must be > 0", field="--ratios")
    return vals


def split_names(n: int) -> tuple[str, ...]:
    return ("train", "test") if n == 2 else ("train", "valid", "test")


def _counts(n: int, ratios: Sequence[float]) -> list[int]:
    """Largest-remainder rounding of ``n * ratios``; every split with a ratio > 0 gets at least one
    item when there are enough items (taken from the largest split)."""
    raw = np.asarray(ratios, dtype=float) * n
    c = np.floor(raw).astype(int)
    order = np.argsort(-(raw - c), kind="stable")
    for i in order[: n - int(c.sum())]:
        c[i] += 1
    positive = [i for i, r in enumerate(ratios) if r > 0]
    if n >= len(positive):
        for i in positive:
            if c[i] == 0:
                j = int(np.argmax(c))
                c[j] -= 1
                c[i] += 1
    return c.tolist()


def _assign(ordered: Sequence[str], counts: Sequence[int], names: Sequence[str]) -> dict[str, list[str]]:
    out, s = {}, 0
    for name, k in zip(names, counts):
        out[name] = list(ordered[s:s + k])
        s += k
    return out


def make_splits(users: dict[str, str | None], by: str, ratios: Sequence[float], seed: int) -> dict[str, list[str]]:
    """Pure split logic: ``users`` maps episode id -> user (or None); returns split name -> sorted ids.

    With ``by='user'`` the result also holds ``louo/<user>/train`` and ``louo/<user>/test``.
    Deterministic for a given ``seed`` and set of episodes (input order does not matter).
    """
    if by == "image":
        raise SurgkitError("image splits assign images, not episodes: use make_image_splits", field="--by")
    if by not in STRATEGIES:
        raise SurgkitError(f"unknown split strategy {by!r}; use one of {list(STRATEGIES)}", field="--by")
    ratios = parse_ratios(ratios)
    names = split_names(len(ratios))
    rng = np.random.default_rng(seed)
    eids = sorted(users)
    if not eids:
        raise SurgkitError("no episodes to split", field="episodes")
    if by == "random":
        order = [eids[i] for i in rng.permutation(len(eids))]
        result = _assign(order, _counts(len(order), ratios), names)
    elif by == "episode":
        # Rank every episode inside its user after a seeded shuffle; sorting on the rank fraction
        # interleaves users, so each split takes about the same share of every user's episodes.
        groups: dict[str, list[str]] = {}
        for e in eids:
            groups.setdefault(users[e] or "", []).append(e)
        keys = []
        for g in sorted(groups):
            members = [groups[g][i] for i in rng.permutation(len(groups[g]))]
            for rank, e in enumerate(members):
                keys.append(((rank + 0.5) / len(members), rng.random(), e))
        order = [e for _, _, e in sorted(keys)]
        result = _assign(order, _counts(len(order), ratios), names)
    else:
        missing = [e for e in eids if not users[e]]
        if missing:
            raise SurgkitError(f"{len(missing)} episodes have no 'user' attribute (e.g. {missing[0]!r}); "
                               "use --by episode or --by random", field=f"episodes/{missing[0]}/user")
        ulist = sorted({str(users[e]) for e in eids})
        bad = [u for u in ulist if "/" in u or u in (".", "..")]
        if bad:
            raise SurgkitError(f"user {bad[0]!r} cannot name a fold (contains '/')", field="user")
        uorder = [ulist[i] for i in rng.permutation(len(ulist))]
        per_split = _assign(uorder, _counts(len(uorder), ratios), names)
        result = {name: [e for e in eids if users[e] in set(us)] for name, us in per_split.items()}
        for u in ulist:
            result[f"{LOUO}/{u}/train"] = [e for e in eids if users[e] != u]
            result[f"{LOUO}/{u}/test"] = [e for e in eids if users[e] == u]
    return {k: sorted(v) for k, v in result.items()}


def _existing(h5: h5py.File, names: Sequence[str]) -> list[str]:
    if "mask" not in h5:
        return []
    return [n for n in names if n in h5["mask"]]


def split_file(path: str | Path, by: str, ratios: str | Sequence[float] = (0.7, 0.2, 0.1), seed: int = 0,
               prefix: str | None = None, force: bool = False) -> dict[str, list[str]]:
    """Compute splits for the episodes of ``path`` and write them into it atomically.

    :param prefix: store the splits under ``mask/<prefix>/...`` instead of ``mask/...``.
    :param force: replace splits of the same names (and, for ``by='user'``, all old LOUO folds).
    :returns: split name (as written, with prefix) -> episode ids.
    """
    path = Path(path)
    if by not in STRATEGIES:
        raise SurgkitError(f"unknown split strategy {by!r}; use one of {list(STRATEGIES)}", field="--by")
    ratios = parse_ratios(ratios)
    if prefix is not None:
        prefix = prefix.strip("/")
        if not prefix or any(p in (".", "..") for p in prefix.split("/")):
            raise SurgkitError(f"invalid split prefix {prefix!r}", field="--prefix")
    pre = f"{prefix}/" if prefix else ""
    if by == "image":
        return split_images_file(path, ratios, seed=seed, pre=pre, force=force)
    with SurgFile(path) as f:
        users = {}
        for eid in f.episode_ids():
            u = f.group(eid).attrs.get("user")
            u = read_attr(u) if u is not None else None
            users[eid] = str(u) if u not in (None, "") else None
    splits = {pre + k: v for k, v in make_splits(users, by, ratios, seed).items()}
    with open_h5(path) as h5:
        clash = _existing(h5, list(splits))
        louo_group = f"{pre}{LOUO}"
        old_louo = by == "user" and "mask" in h5 and louo_group in h5["mask"]
    if (clash or old_louo) and not force:
        what = clash[0] if clash else louo_group
        raise SurgkitError(f"split {what!r} already exists; pass --force to replace it", path=path,
                           field=f"mask/{what}")
    with atomic_path(path, copy_existing=True) as tmp:
        with h5py.File(tmp, "r+") as h5:
            m = h5.require_group("mask")
            if by == "user" and louo_group in m:
                del m[louo_group]  # stale folds of users that may be gone
            for name, ids in splits.items():
                write_split(h5, name, ids)
                # How the split was made, so it can be re-created exactly.
                m[name].attrs["by"] = by
                m[name].attrs["ratios"] = ",".join(f"{r:g}" for r in ratios)
                m[name].attrs["seed"] = int(seed)
    return splits


# ---------------------------------------------------------------- image-level splits

def make_image_splits(n_images: dict[str, int], ratios: Sequence[float], seed: int) -> dict[str, dict[str, np.ndarray]]:
    """Pure image split logic: ``n_images`` maps episode id -> image count; returns split name ->
    {episode id -> sorted image indices}.

    Each episode is shuffled on its own (seeded by ``seed`` and its id), so an episode's split does
    not change when other episodes are added to the file.
    """
    ratios = parse_ratios(ratios)
    names = split_names(len(ratios))
    out: dict[str, dict[str, np.ndarray]] = {n: {} for n in names}
    for eid in sorted(n_images):
        m = int(n_images[eid])
        rng = np.random.default_rng([int(seed), zlib.crc32(eid.encode())])
        order = rng.permutation(m)
        s = 0
        for name, k in zip(names, _counts(m, ratios)):
            out[name][eid] = np.sort(order[s:s + k]).astype(np.int64)
            s += k
    return out


def _image_counts(f: SurgFile) -> dict[str, int]:
    from surgkit.data.coco import annotated_camera, episode_annotations, image_episodes, image_sizes

    counts = {}
    for eid in image_episodes(f):
        if "images" not in f.group(eid):
            continue
        cam = annotated_camera(f, eid, episode_annotations(f, eid))
        counts[eid] = len(image_sizes(f, eid, cam))
    return counts


def split_images_file(path: str | Path, ratios: str | Sequence[float] = (0.7, 0.2, 0.1), seed: int = 0,
                      pre: str = "", force: bool = False) -> dict[str, dict[str, np.ndarray]]:
    """Split the images of every image episode of ``path`` and write ``image_mask/<pre><name>/<eid>``.

    :param pre: name prefix (``"fold1/"``), as ``--prefix`` gives it.
    :returns: split name (with prefix) -> {episode id -> image indices}.
    """
    path = Path(path)
    ratios = parse_ratios(ratios)
    with SurgFile(path) as f:
        counts = _image_counts(f)
    if not counts:
        raise SurgkitError("the file has no image episode to split by image", path=path, field="--by")
    splits = {pre + k: v for k, v in make_image_splits(counts, ratios, seed).items()}
    with open_h5(path) as h5:
        clash = [n for n in splits if IMAGE_MASK in h5 and n in h5[IMAGE_MASK]]
    if clash and not force:
        raise SurgkitError(f"image split {clash[0]!r} already exists; pass --force to replace it", path=path,
                           field=f"{IMAGE_MASK}/{clash[0]}")
    with atomic_path(path, copy_existing=True) as tmp:
        with h5py.File(tmp, "r+") as h5:
            m = h5.require_group(IMAGE_MASK)
            for name, per in splits.items():
                if name in m:
                    del m[name]
                g = m.create_group(name)
                for eid, idx in per.items():
                    g.create_dataset(eid, data=np.asarray(idx, dtype=np.int64))
                g.attrs["by"] = "image"
                g.attrs["ratios"] = ",".join(f"{r:g}" for r in ratios)
                g.attrs["seed"] = int(seed)
    return splits


def image_split_names(f: SurgFile) -> list[str]:
    """Names of the image splits in the file (``image_mask/<name>`` groups holding index lists)."""
    h5 = f.h5
    if IMAGE_MASK not in h5:
        return []
    out: list[str] = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Group) and any(isinstance(v, h5py.Dataset) for v in obj.values()):
            out.append(name)

    h5[IMAGE_MASK].visititems(visit)
    return sorted(out)


def image_split(f: SurgFile | str | Path, name: str) -> dict[str, np.ndarray]:
    """Image indices of image split ``name``: episode id -> (k,) int64, sorted.

    :raises SurgkitError: when the file has no image split of that name.
    """
    if not isinstance(f, SurgFile):
        with SurgFile(f) as sf:
            return image_split(sf, name)
    key = name.strip("/")
    h5 = f.h5
    if IMAGE_MASK not in h5 or key not in h5[IMAGE_MASK] or not isinstance(h5[IMAGE_MASK][key], h5py.Group):
        raise SurgkitError(f"no image split {name!r}; the file has {image_split_names(f)}", path=f.path,
                           field=f"{IMAGE_MASK}/{key}")
    g = h5[IMAGE_MASK][key]
    return {eid: np.asarray(d[()], dtype=np.int64) for eid, d in g.items() if isinstance(d, h5py.Dataset)}
