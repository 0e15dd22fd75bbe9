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
# the way a step does with its activations, and reports the median and the largest count of minor page faults
# in a round over the last 20 rounds (with glibc's defaults this pattern faults 7,169 pages, 28 MiB, every round).
# The median, not the mean: on a shared 2-core CI host an odd round now and then faults a block in again (a
# mean of 1,075 per round was seen once where every other run gave 0), which says nothing about reuse.
_PROBE = textwrap.dedent("""
    import resource, statistics, sys, threading
    import torch
    from service.memory import keep_freed_memory
    mode, sizes = sys.argv[1], [int(m) for m in sys.argv[2].split(",")]
    applied = keep_freed_memory(large_blocks=mode == "large") if mode != "default" else False
    per_round = []
    def rounds():
        for i in range(25):
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            live = []
            for mib in sizes:
                live.append(torch.empty(mib * 2 ** 20, dtype=torch.uint8).fill_(1))
                if len(live) > 3:
                    live.pop(0)
            del live
            if i >= 5:
                per_round.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    t = threading.Thread(target=rounds)
    t.start()
    t.join()
    print(applied, int(statistics.median(per_round)), max(per_round))
""")

STEP_MIB = "7,7,14,3,7,28,1,7"  # an inference step's activations
TRAINING_MIB = "75,37,150,75,19,75,37,9"  # a training step's: [16, 32, 192, 192] fp32 is 75 MiB


def _probe(mode: str, sizes: str = STEP_MIB, env: dict[str, str] | None = None) -> tuple[bool, int]:
    # A fresh interpreter in a clean environment: nothing the test session's imports or fixtures put in
    # os.environ (thread-pool or allocator settings) reaches the allocator being measured.
    base = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG", "TMPDIR")}
    done = subprocess.run([sys.executable, "-c", _PROBE, mode, sizes], capture_output=True, text=True, timeout=60,
                          env={**base, **(env or {})}, cwd=REPO, check=True)
    applied, median, _largest = done.stdout.split()
    return applied == "True", int(median)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_reuses_freed_blocks_instead_of_faulting_them_in_again() -> None:
    _, faults_default = _probe("default")
    applied, faults = _probe("tuned")
    assert applied
    # median per round here: glibc's defaults 7,169; tuned 0
    assert faults_default > 3000, f"{faults_default} faults per round by default: the probe no longer shows the problem"
    assert faults < faults_default / 10, f"{faults} page faults per round against {faults_default}: blocks not reused"


def test_glibc_variables_set_by_the_user_win(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MALLOC_MMAP_THRESHOLD_", "131072")
    assert keep_freed_memory() is False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_training_blocks_above_the_mmap_threshold_are_reused_with_large_blocks() -> None:
    # 75-150 MiB blocks are above glibc's largest mmap threshold (32 MiB): the inference settings alone map and
    # unmap them every time (median 105,000-115,000 faults, 420 MiB, per round here); large_blocks serves them
    # from the heap (median 0)
    _, faults_inference = _probe("tuned", TRAINING_MIB)
    applied, faults = _probe("large", TRAINING_MIB)
    assert applied
    assert faults_inference > 50_000, f"{faults_inference} faults per round: the probe no longer shows the problem"
    assert faults < faults_inference / 5, f"{faults} faults per round against {faults_inference}: blocks not reused"


def test_the_train_command_asks_for_large_blocks() -> None:
    from service.cli import build_parser

    assert build_parser().parse_args(["train", "-o", "x"]).large_allocations is True
    assert getattr(build_parser().parse_args(["track", "v", "-o", "x"]), "large_allocations", False) is False
