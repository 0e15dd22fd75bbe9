"""The plane's affine maps: composing, inverting, and a similarity's parts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gsdt_core.affine import apply_affine, compose_affine, invert_affine, similarity_parts


def test_affine_helpers_compose_and_invert() -> None:
    a = np.array([[0.9, -0.2, 5.0], [0.2, 0.9, -3.0]])
    b = np.array([[1.1, 0.1, -2.0], [-0.1, 1.1, 7.0]])
    p = np.array([[10.0, 20.0], [-4.0, 3.5]])
    assert apply_affine(compose_affine(a, b), p) == pytest.approx(apply_affine(a, apply_affine(b, p)))
    assert apply_affine(invert_affine(a), apply_affine(a, p)) == pytest.approx(p)


@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.full((2, 3), np.nan), np.eye(3)])
def test_invert_affine_refuses_what_has_no_inverse(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="invertible"):
        invert_affine(bad)


def test_similarity_parts_reads_rotation_shift_and_scale() -> None:
    angle, scale = 0.3, 1.5
    c, s = scale * math.cos(angle), scale * math.sin(angle)
    rotation, shift, got = similarity_parts(np.array([[c, -s, 4.0], [s, c, -2.0]]))
    assert got == pytest.approx(scale)
    assert shift.tolist() == [4.0, -2.0]
    assert rotation == pytest.approx(np.array([[c, -s], [s, c]]))
    with pytest.raises(ValueError, match=r"^expected a finite \[2, 3\] affine matrix, got shape \[3, 3\]$"):
        similarity_parts(np.eye(3))
    with pytest.raises(ValueError, match=r"^expected a finite \[2, 3\] affine matrix, got \[\[nan"):
        similarity_parts(np.full((2, 3), np.nan))
