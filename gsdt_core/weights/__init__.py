"""The bundled default model (see MODEL_CARD.md in this folder)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_WEIGHTS = Path(__file__).with_name("gsdt_light.pt")


def default_weights_path() -> Path:
    """Path of the bundled default checkpoint; a clear error when the package was installed without it."""
    if not DEFAULT_WEIGHTS.is_file():
        raise FileNotFoundError(
            f"the bundled default model {DEFAULT_WEIGHTS} is missing; "
            "pass --weights PATH (GSDT_WEIGHTS for the service)"
        )
    return DEFAULT_WEIGHTS
