"""The frames ``gsdt track`` or ``gsdt stream`` could not decode (a folder's or sequence's image file, a video's
damaged data): skipped, said."""

from __future__ import annotations

from pathlib import Path

from service.commands.live import say_on_stderr


class UnreadableFrames:
    """Told of each frame that could not be decoded (``gsdt_core.io.sources.OnUnreadable``: an image file, a
    video's damaged data), which the source then skips, as Ultralytics' loaders skip a broken image: an empty or
    broken file among a night's frames costs that frame, not the run. The first :attr:`SHOWN` are named on stderr
    as they are met, the rest only counted (a folder of broken files prints a few lines, not thousands);
    :meth:`summary` says how many."""

    SHOWN = 5

    def __init__(self, command: str) -> None:
        self._say = say_on_stderr(command)  # the lines' prefix: "gsdt track"
        self.count = 0

    def __call__(self, frame_index: int, path: Path, why: str) -> None:
        self.count += 1
        if self.count <= self.SHOWN:
            self._say(f"warning: frame {frame_index} ({path.name}) skipped: {why}")
        elif self.count == self.SHOWN + 1:
            self._say("warning: more frames that cannot be decoded: skipped and counted, not named")

    def summary(self) -> str:
        """``"; 7 frames that could not be decoded skipped"`` for the end-of-run line, "" when there were none."""
        if not self.count:
            return ""
        return f"; {self.count} frame{'s' if self.count != 1 else ''} that could not be decoded skipped"
