"""``gsdt_core.bench.BenchPlan``: every option of a ``gsdt bench`` run resolved and checked before anything is
timed (the run itself is measured end to end in ``tests/gsdt_core/test_perf_precision.py``)."""

from __future__ import annotations

import pytest

from gsdt_core.bench import BenchPlan


def test_a_full_and_a_quick_plan_take_their_counts_unless_given() -> None:
    full, quick = BenchPlan.create(), BenchPlan.create(quick=True)
    assert (full.light_frames, full.paper_frames, full.rounds) == (30, 8, 10)
    assert (quick.light_frames, quick.paper_frames, quick.rounds) == (4, 1, 2)
    given = BenchPlan.create(quick=True, light_frames=7, rounds=3)
    assert (given.light_frames, given.paper_frames, given.rounds) == (7, 1, 3)


def test_the_baseline_comes_first_once_and_the_headline_is_the_last_variant() -> None:
    plan = BenchPlan(variants=("int8", "fp32-eager", "auto"))
    assert plan.variants == ("fp32-eager", "int8", "auto") and plan.headline == "auto"
    assert BenchPlan(variants=("fp32",)).variants == ("fp32-eager", "fp32")


def test_the_configuration_takes_the_plan_input_size() -> None:
    plan = BenchPlan(light_input=(256, 192))
    assert plan.config("light").input_size == (256, 192)
    assert plan.config("paper").input_size == BenchPlan().config("paper").input_size != (256, 192)


@pytest.mark.parametrize(("options", "message"), [
    ({"variants": ("fp32", "int4")}, "unknown variant 'int4': expected fp32-eager or MODE"),
    ({"variants": ("bf16+jit",)}, "unknown variant 'bf16\\+jit'"),
    ({"configs": ("light", "tiny")}, "unknown config 'tiny'; expected paper or light"),
    ({"batch": 0}, "--batch must be at least 1, got 0"),
])
def test_a_bad_option_is_refused_naming_what_is_accepted(options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        BenchPlan(**options)
