"""The one WxH parser and the one duplicate-episode-id check that every reader and command uses."""
from __future__ import annotations

import numpy as np
import pytest

from surgkit.core.errors import SurgkitError
from surgkit.core.parsing import parse_size
from surgkit.data.format import Episode, check_unique_ids, duplicate_ids


def test_parse_size():
    assert parse_size("320x240") == (320, 240)
    assert parse_size("64X48") == (64, 48)
    assert parse_size((32, 16)) == (32, 16)
    assert parse_size(None) is None and parse_size("") is None
    for bad in ("big", "320", "320x240x3", "axb", "3.5x2"):
        with pytest.raises(SurgkitError, match=r"^--size: expected WIDTHxHEIGHT"):
            parse_size(bad)
    with pytest.raises(SurgkitError, match=r"^--size: each side must be at least 1 px, got 0x240"):
        parse_size("0x240")
    with pytest.raises(SurgkitError, match=r"^--video-size: each side must be at least 16 px, got 8x240"):
        parse_size("8x240", field="--video-size", min_px=16)


def _ep(eid: str, src: str) -> Episode:
    return Episode(id=eid, time_s=np.arange(3) / 10.0, streams={}, attrs={"source_file": src})


def test_duplicate_ids_and_check_unique_ids():
    assert duplicate_ids([("a", 1), ("b", 2), ("a", 3), ("a", 4)]) == {"a": [1, 3, 4]}
    assert duplicate_ids([("a", 1), ("b", 2)]) == {}
    eps = [_ep("x", "one.bag"), _ep("y", "two.bag")]
    assert check_unique_ids(iter(eps)) == eps  # any iterable in, a list out
    with pytest.raises(SurgkitError) as e:
        check_unique_ids([*eps, _ep("x", "three.bag")])
    assert str(e.value) == "three.bag: episode id 'x' also comes from one.bag; rename one file"
    with pytest.raises(SurgkitError) as e:  # explicit sources and hint
        check_unique_ids([_ep("x", "?"), _ep("x", "?")], ["a.csv", "b.csv"], hint="set episode.id in the map")
    assert str(e.value) == "b.csv: episode id 'x' also comes from a.csv; set episode.id in the map"
