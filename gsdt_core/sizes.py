"""Network input sizes as users write them: ``"768x576"``, ``(768, 576)`` or ``"auto"``.

One parser for every front-end (``gsdt_core.track``, the CLI's ``--input-size`` / ``--size``, the service's
``GSDT_INPUT_SIZE``); each passes the name the user wrote, so the error says what was wrong where. Torch-free.
"""

from __future__ import annotations

from collections.abc import Sequence

AUTO_SIZE = "auto"  # StreamOptions.input_size: chosen per stream (gsdt_core.input_sizer)
STRIDE = 32  # the backbone's deepest downsampling: input sides are multiples of it


def check_size(width: int, height: int, name: str = "input_size") -> tuple[int, int]:
    """``(width, height)`` if both are positive multiples of 32, else ValueError naming ``name``."""
    if width <= 0 or height <= 0 or width % STRIDE or height % STRIDE:
        raise ValueError(f"{name}: expected positive multiples of {STRIDE}, got {width}x{height}")
    return width, height


def parse_wxh(text: str, name: str = "input_size", example: str = "768x576") -> tuple[int, int]:
    """``"768x576"`` (any case, spaces around) -> ``(768, 576)``, checked as :func:`check_size`."""
    parts = text.strip().lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"{name}: expected WxH such as {example!r}, got {text!r}")
    return check_size(int(parts[0]), int(parts[1]), name)


def parse_input_size(value: str | Sequence[int], name: str = "input_size") -> tuple[int, int] | None:
    """``"auto"`` -> None (each stream's own choice); ``"768x576"`` or ``(768, 576)`` -> ``(768, 576)``.

    Raises ValueError, naming ``name``, unless the width and height are positive multiples of 32."""
    if isinstance(value, str):
        return None if value.strip().lower() == AUTO_SIZE else parse_wxh(value, name)
    if len(value) != 2:
        raise ValueError(f"{name}: expected (width, height), got {tuple(value)!r}")
    return check_size(int(value[0]), int(value[1]), name)
