"""The one input-size parser every front-end uses (gsdt_core.sizes)."""

from __future__ import annotations

import pytest

from gsdt_core.sizes import parse_input_size, parse_wxh


@pytest.mark.parametrize(("value", "expected"), [
    ("auto", None), (" AUTO ", None), ("768x576", (768, 576)), ("512X384", (512, 384)), (" 640 x 480 ", (640, 480)),
    ((512, 384), (512, 384)), ([1088, 608], (1088, 608)),
])
def test_sizes_users_write_are_read(value: str | tuple[int, int], expected: tuple[int, int] | None) -> None:
    assert parse_input_size(value) == expected


@pytest.mark.parametrize(("value", "message"), [
    ("700x500", "--input-size: expected positive multiples of 32, got 700x500"),
    ("0x0", "--input-size: expected positive multiples of 32, got 0x0"),
    ("axb", "--input-size: expected WxH such as '768x576', got 'axb'"),
    ("768x", "--input-size: expected WxH such as '768x576', got '768x'"),
    ("-32x32", "--input-size: expected WxH such as '768x576', got '-32x32'"),
    ("768x576x3", "--input-size: expected WxH such as '768x576', got '768x576x3'"),
    ((512, 384, 3), "--input-size: expected (width, height), got (512, 384, 3)"),
    ((500, 384), "--input-size: expected positive multiples of 32, got 500x384"),
])
def test_a_bad_size_names_where_it_came_from_and_what_was_expected(value: str | tuple[int, ...],
                                                                   message: str) -> None:
    with pytest.raises(ValueError) as caught:
        parse_input_size(value, "--input-size")
    assert str(caught.value) == message


def test_auto_is_not_a_fixed_size() -> None:
    with pytest.raises(ValueError, match="--crop: expected WxH such as '384x384', got 'auto'"):
        parse_wxh("auto", "--crop", "384x384")
