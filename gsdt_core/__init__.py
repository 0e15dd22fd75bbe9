"""gsdt_core: the GSDT network, the online tracker and the offline tools (no web framework here).

``gsdt_core.track(source)`` tracks a video, folder, stream, camera or images in this process, and
``gsdt_core.stream_tracker()`` frames pushed one at a time (:mod:`gsdt_core.python_api`); they are imported
when first used, so ``import gsdt_core`` stays light (no torch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["StreamTracker", "TrackStream", "TrackedFrame", "__version__", "load_engine", "stream_tracker", "track"]

if TYPE_CHECKING:
    from gsdt_core.offline import TrackedFrame
    from gsdt_core.python_api import StreamTracker, TrackStream, load_engine, stream_tracker, track


def __getattr__(name: str) -> Any:
    if name in ("track", "stream_tracker", "load_engine", "TrackStream", "StreamTracker"):
        from gsdt_core import python_api

        return getattr(python_api, name)
    if name == "TrackedFrame":
        from gsdt_core.offline import TrackedFrame

        return TrackedFrame
    raise AttributeError(f"module 'gsdt_core' has no attribute {name!r}")
