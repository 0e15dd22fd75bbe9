"""service.memory: the allocator keeps a step's freed activations for the next frame (no page faults per frame)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from service.memory import keep_freed_memory

REPO = Path(__file__).resolve().parents[2]

# In a fresh interpreter (a clean allocator): a worker thread allocates, writes and frees tensors of 1-28 MiB
# the way a step does with its activations, and reports the minor page faults per round over the last 20 rounds
# (with glibc's defaults this pattern faults ~7,000 pages, 28 MiB, per round).
_PROBE = textwrap.dedent("""
    import resource, sys, threading
    import torch
    from service.memory import keep_freed_memory
    applied = keep_freed_memory() if sys.argv[1] == "tuned" else False
    out = {}
    def rounds():
        for i in range(25):
            if i == 5:
                out["f0"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            live = []
            for mib in (7, 7, 14, 3, 7, 28, 1, 7):
                live.append(torch.empty(mib * 2 ** 20, dtype=torch.uint8).fill_(1))
                if len(live) > 3:
                    live.pop(0)
            del live
        out["f1"] = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = threading.Thread(target=rounds)
    t.start()
    t.join()
    print(applied, (out["f1"] - out["f0"]) // 20)
""")


def _probe(mode: str, env: dict[str, str] | None = None) -> tuple[bool, int]:
    # A fresh interpreter in a clean environment: nothing the test session's imports or fixtures put in
    # os.environ (thread-pool or allocator settings) reaches the allocator being measured.
    base = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG", "TMPDIR")}
    done = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=60,
                          env={**base, **(env or {})}, cwd=REPO, check=True)
    applied, faults = done.stdout.split()
    return applied == "True", int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_reuses_freed_blocks_instead_of_faulting_them_in_again() -> None:
    applied, faults = _probe("tuned")
    assert applied
    # glibc's defaults: 3,500-7,200 faults per round here; tuned: 0-180 (a few small allocations still fault)
    assert faults < 1000, f"{faults} page faults per round: freed blocks were not reused"


def test_glibc_variables_set_by_the_user_win(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
