"""Parsers for option values that several commands share."""
from __future__ import annotations

from surgkit.core.errors import SurgkitError


def parse_size(size: str | tuple[int, int] | None, *, field: str = "--size",
               min_px: int = 1) -> tuple[int, int] | None:
    """``"WxH"`` (e.g. ``"320x240"``, case-insensitive) or a ``(w, h)`` pair as ``(width, height)`` in px.

    :param size: the text (or pair); None or ``""`` means "not given" and returns None.
    :param field: the option named in error messages.
    :param min_px: the smallest side allowed.
    :raises SurgkitError: for text that is not two integers around an ``x``, or a side below ``min_px``.
    """
    if size is None or size == "":
        return None
    if isinstance(size, tuple):
        w, h = size
    else:
        try:
            w, h = (int(v) for v in str(size).lower().split("x"))
        except ValueError:
            raise SurgkitError(f"expected WIDTHxHEIGHT such as 320x240, got {size!r}", field=field) from None
    if w < min_px or h < min_px:
        raise SurgkitError(f"each side must be at least {min_px} px, got {w}x{h}", field=field)
    return int(w), int(h)
