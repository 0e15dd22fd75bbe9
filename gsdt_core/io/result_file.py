"""The text file a result writer writes frame by frame (MOT rows, JSON lines): opened on creation, flushed on
request (a live run's lines are readable as they come), closed once (a context manager)."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Self, TextIO


class ResultFile:
    """A result file open for writing; subclasses write their lines through :meth:`_write`."""

    def __init__(self, path: Path | str) -> None:
        """Open (create or truncate) ``path``; its parent folders are created."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle: TextIO | None = self.path.open("w", encoding="utf-8")

    def _write(self, text: str) -> None:
        """Append ``text``; raises ValueError once the file is closed."""
        if self._handle is None:
            raise ValueError(f"expected an open writer, {self.path} is already closed")
        self._handle.write(text)

    def flush(self) -> None:
        """Push what was written so far to the file."""
        if self._handle is not None:
            self._handle.flush()

    def close(self) -> None:
        """Flush and close the file (calling it twice is harmless)."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()
