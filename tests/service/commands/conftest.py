"""Fixtures of the command tests: the service tests' engine saved as a checkpoint the commands load."""

from __future__ import annotations

from pathlib import Path

import pytest

from gsdt_core.models.checkpoint import save_checkpoint
from gsdt_core.pipeline import Engine


@pytest.fixture(scope="module")
def weights(engine: Engine, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bundled model's network as a checkpoint file (``--weights``)."""
    path = tmp_path_factory.mktemp("weights") / "command-test.pt"
    save_checkpoint(engine.model, path)
    return path
