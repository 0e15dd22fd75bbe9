"""Running the model's start-up work on a thread that ends, so that the inference worker's OpenMP pool is the
process's only one.

Why: PyTorch's CPU kernels run on OpenMP (libgomp), which keeps a pool of worker threads per thread that has run
a parallel region, for as long as that thread lives. Loading and warming up the model on a long-lived thread (the
event loop's, or ``asyncio.to_thread``'s executor, whose threads stay) leaves a second pool behind the worker's;
with more OpenMP threads than cores libgomp stops spinning between parallel regions, and every region of every
step then waits for its threads to be woken. Measured with `gsdt serve` and the bundled model on this 2-core
machine: the server's engine step was 118-158 ms with the load on ``asyncio.to_thread`` against 75-80 ms for the
same step in a single-threaded process; with the load on a thread that has ended, 74-86 ms.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


async def run_in_passing_thread(fn: Callable[..., T], *args: object, name: str = "gsdt-load") -> T:
    """``fn(*args)`` on a new thread, awaited without blocking the event loop; the thread has ended (and its
    OpenMP pool with it) when this returns. Exceptions from ``fn`` are raised here."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[T] = loop.create_future()

    def settle(result: T | None, error: BaseException | None) -> None:
        if done.cancelled():
            return
        if error is not None:
            done.set_exception(error)
        else:
            done.set_result(result)  # type: ignore[arg-type]  # a T: result is None only with an error

    def run() -> None:
        try:
            outcome: tuple[T | None, BaseException | None] = (fn(*args), None)
        except BaseException as exc:  # noqa: BLE001 - handed to the awaiting coroutine
            outcome = (None, exc)
        try:
            loop.call_soon_threadsafe(settle, *outcome)
        except RuntimeError:  # the loop has closed (the service stopped while loading): nobody waits
            pass

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    try:
        return await done
    finally:
        # fn has returned; what is left of the thread is its exit (the OpenMP pool's teardown)
        await asyncio.to_thread(thread.join)
