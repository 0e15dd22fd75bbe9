"""The ``seqinfo.ini`` file of a MOTChallenge sequence folder.

A MOTChallenge sequence folder looks like::

    <seq>/seqinfo.ini      [Sequence] name, imDir, frameRate, seqLength, imWidth, imHeight, imExt
    <seq>/img1/000001.jpg  frames numbered from 1, zero-padded to 6 digits
    <seq>/gt/gt.txt        ground truth (training sequences only)
"""

from __future__ import annotations

import configparser
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

SEQINFO_FILENAME = "seqinfo.ini"


@dataclass(frozen=True)
class SequenceInfo:
    """The ``[Sequence]`` section of a ``seqinfo.ini``; fields missing from the file are ``None``.

    Attributes:
        name: sequence name (the folder name when the file gives none).
        im_dir: image folder relative to the sequence folder (``img1`` when the file gives none).
        frame_rate: frames per second, or ``None``.
        seq_length: number of frames, numbered ``1..seq_length``, or ``None``.
        im_width: image width in pixels, or ``None``.
        im_height: image height in pixels, or ``None``.
        im_ext: image file extension with its dot (``.jpg`` when the file gives none).
    """

    name: str
    im_dir: str = "img1"
    frame_rate: float | None = None
    seq_length: int | None = None
    im_width: int | None = None
    im_height: int | None = None
    im_ext: str = ".jpg"


_Number = TypeVar("_Number", int, float)


class _CaseKeepingParser(configparser.ConfigParser):
    """Keeps camelCase keys (imDir, frameRate, ...) as written (ConfigParser lower-cases them by default)."""

    def optionxform(self, optionstr: str) -> str:
        return optionstr


def _optional_number(section: configparser.SectionProxy, key: str, kind: type[_Number], path: Path) -> _Number | None:
    raw = section.get(key)
    if raw is None or raw.strip() == "":
        return None
    try:
        value = kind(float(raw)) if kind is int else kind(raw)
    except ValueError:
        raise ValueError(f"{path}: expected a number for '{key}' in [Sequence], got {raw!r}") from None
    if kind is int and float(raw) != value:
        raise ValueError(f"{path}: expected a whole number for '{key}' in [Sequence], got {raw!r}")
    if value <= 0:
        raise ValueError(f"{path}: expected a positive '{key}' in [Sequence], got {raw!r}")
    return value


def read_seqinfo(path: Path | str) -> SequenceInfo:
    """Read a ``seqinfo.ini``.

    Args:
        path: the ``seqinfo.ini`` file, or the sequence folder holding it.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is not an INI file with a ``[Sequence]`` section, or a number field is not a
            positive number.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SEQINFO_FILENAME
    if not path.is_file():
        raise FileNotFoundError(f"expected a MOTChallenge {SEQINFO_FILENAME} file at {path}, found none")
    parser = _CaseKeepingParser(interpolation=None)
    try:
        parser.read(path, encoding="utf-8")
    except (configparser.Error, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: expected an INI file with a [Sequence] section, could not parse it: {err}") from None
    if "Sequence" not in parser:
        raise ValueError(f"{path}: expected a [Sequence] section, found sections {parser.sections()}")
    section = parser["Sequence"]
    name = (section.get("name") or "").strip() or path.parent.name
    im_ext = (section.get("imExt") or ".jpg").strip()
    if not im_ext.startswith("."):
        im_ext = "." + im_ext
    return SequenceInfo(
        name=name,
        im_dir=(section.get("imDir") or "img1").strip(),
        frame_rate=_optional_number(section, "frameRate", float, path),
        seq_length=_optional_number(section, "seqLength", int, path),
        im_width=_optional_number(section, "imWidth", int, path),
        im_height=_optional_number(section, "imHeight", int, path),
        im_ext=im_ext,
    )


def write_seqinfo(path: Path | str, info: SequenceInfo) -> Path:
    """Write ``info`` as a ``seqinfo.ini`` (``path`` is the file or the sequence folder); return the file path.

    Fields that are ``None`` are left out.
    """
    path = Path(path)
    if path.is_dir():
        path = path / SEQINFO_FILENAME
    lines = ["[Sequence]", f"name={info.name}", f"imDir={info.im_dir}"]
    if info.frame_rate is not None:
        rate = info.frame_rate
        lines.append(f"frameRate={int(rate) if float(rate).is_integer() else rate}")
    for key, value in (("seqLength", info.seq_length), ("imWidth", info.im_width), ("imHeight", info.im_height)):
        if value is not None:
            lines.append(f"{key}={value}")
    lines.append(f"imExt={info.im_ext}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
