"""Saving and strictly loading checkpoints: ours (configuration inside) and the released GSDT ones.

Released checkpoints are ``{"epoch": n, "state_dict": {...}}`` with keys prefixed ``module.model.``, ``model.``,
``module.`` or bare, in the layout of the released code (``base.*``, ``dla_up.*``, ``ida_up.*``, ``gnn.{i}.*``,
heads ``hm/wh/id/reg`` after the last GNN layer and ``hm_{i}/...`` on the input of layer i). Loading is strict:
every model key must be filled with the right shape; the only keys skipped are the two known leftovers of the
released training code (the DLA ImageNet classifier ``base.fc.*`` and the loss module's ``loss.*`` training
state), and they are reported.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from gsdt_core.config import ModelConfig, official_config
from gsdt_core.models.factory import build_model
from gsdt_core.models.gsdt import GSDT

FORMAT_TAG = "gsdt-checkpoint-v1"
# Keys the released training code leaves in its checkpoints that are not part of the network.
KNOWN_EXTRAS = re.compile(r"^(base\.fc\.(weight|bias)|loss\.classifier\.(weight|bias)|loss\.s_det|loss\.s_id)$")
_PREFIXES = ("module.model.", "model.", "module.")
_HEAD_KEY = re.compile(r"^(hm|wh|id|reg)(?:_(\d+))?\.(.*)$")


class CheckpointError(ValueError):
    """A checkpoint that does not fit the model: names the missing, unexpected and mis-shaped keys."""


@dataclass
class LoadReport:
    """What loading did: the configuration used and the known extras it skipped."""

    config: ModelConfig
    source_format: str
    skipped: list[str] = field(default_factory=list)


def _strip_prefix(key: str) -> str:
    for p in _PREFIXES:
        if key.startswith(p):
            return key[len(p):]
    return key


def official_to_ours(key: str, num_layers: int) -> str:
    """Map a released-code key to this model's key (``hm_0.0.weight`` -> ``heads.0.hm.0.weight``)."""
    for top in ("base.", "dla_up.", "ida_up."):
        if key.startswith(top):
            return "backbone." + key
    m = _HEAD_KEY.match(key)
    if m:
        name, idx, rest = m.groups()
        layer = num_layers if idx is None else int(idx)
        return f"heads.{layer}.{name}.{rest}"
    return key  # gnn.{i}.* keeps its name


def ours_to_official(key: str, num_layers: int) -> str:
    """Inverse of ``official_to_ours``."""
    if key.startswith("backbone."):
        return key[len("backbone."):]
    m = re.match(r"^heads\.(\d+)\.(hm|wh|id|reg)\.(.*)$", key)
    if m:
        layer, name, rest = int(m.group(1)), m.group(2), m.group(3)
        return f"{name}.{rest}" if layer == num_layers else f"{name}_{layer}.{rest}"
    return key


def _shape(t: Tensor) -> str:
    return "x".join(map(str, t.shape)) if t.dim() else "scalar"


def _spell(checkpoint_key: str, ours: str) -> str:
    """``hm_0.2.bias (ours: heads.0.hm.2.bias)``, or the one name when both spell it alike."""
    return ours if checkpoint_key == ours else f"{checkpoint_key} (ours: {ours})"


def _checkpoint_prefix(keys: list[str]) -> str:
    """The prefix (``module.model.``, ``model.``, ``module.`` or none) most of a checkpoint's keys carry."""
    counts: dict[str, int] = {}
    for key in keys:
        prefix = next((p for p in _PREFIXES if key.startswith(p)), "")
        counts[prefix] = counts.get(prefix, 0) + 1
    return max(counts, key=lambda p: counts[p]) if counts else ""


def load_state_strict(model: GSDT, state: dict[str, Tensor], describe: str,
                      checkpoint_names: dict[str, str] | None = None,
                      spell_missing: Callable[[str], str] | None = None) -> None:
    """``model.load_state_dict`` with every key and shape checked, and an error that lists all mismatches.

    Args:
        model: the model to fill.
        state: its keys spelled as the model spells them (``heads.0.hm.2.bias``).
        describe: what the state is, for the error (``released checkpoint /x/gsdt.pth``).
        checkpoint_names: for each key of ``state``, the key as the checkpoint file spells it
            (``module.model.hm_0.2.bias``); the error names both. ``None``: the same spelling.
        spell_missing: how the checkpoint would spell a model key it lacks; ``None``: as the model does.

    Raises:
        CheckpointError: missing, unexpected or mis-shaped keys (up to 20 of each, in both spellings).
    """
    names = checkpoint_names or {}
    expected = model.state_dict()
    missing = sorted(
        _spell(spell_missing(k) if spell_missing else k, k) for k in expected if k not in state
    )
    unexpected = sorted(_spell(names.get(k, k), k) for k in state if k not in expected)
    wrong = sorted(
        f"{_spell(names.get(k, k), k)}: checkpoint {_shape(state[k])}, model {_shape(expected[k])}"
        for k in expected if k in state and tuple(state[k].shape) != tuple(expected[k].shape)
    )
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {', '.join(missing[:20])}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected[:20])}")
        if wrong:
            parts.append(f"shape mismatches ({len(wrong)}): {', '.join(wrong[:20])}")
        raise CheckpointError(f"{describe} does not fit the {model.config.name} model: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)


def read_torch_file(path: Path, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``; a file it cannot read -> CheckpointError naming the file.

    On bytes that are not a PyTorch file, ``torch.load`` raises whatever its unpickler meets first (a text file:
    ``KeyError: 101``; others: UnpicklingError, RuntimeError, EOFError, ...), hence the broad catch.
    """
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- see above
        raise CheckpointError(f"{path}: expected a PyTorch checkpoint (a .pt / .pth file of tensors), could not "
                              f"read it ({type(exc).__name__}: {str(exc)[:200]})") from None


def load_checkpoint(path: str | Path, config: ModelConfig | None = None,
                    map_location: str | torch.device = "cpu") -> tuple[GSDT, LoadReport]:
    """Build the model a checkpoint describes and fill it strictly.

    Our checkpoints carry their configuration; a released GSDT checkpoint (no configuration inside) loads into
    ``config`` or, by default, the ``gsdt-official`` configuration (DLA-34 + DCN, one AGNNConv layer).

    Raises:
        FileNotFoundError: no such file. CheckpointError: not a PyTorch file, not a checkpoint, or one that does
        not fit the model.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    blob: Any = read_torch_file(path, map_location)
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(blob).__name__}")
    if blob.get("format") == FORMAT_TAG:
        cfg = config or ModelConfig.from_dict(blob["config"])
        model = build_model(cfg)
        load_state_strict(model, blob["state_dict"], f"checkpoint {path}")
        return model, LoadReport(cfg, FORMAT_TAG)
    state = blob.get("state_dict", blob)
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: expected a state_dict of tensors (or {{'state_dict': ...}})")
    cfg = config or official_config()
    model = build_model(cfg)
    stripped = {_strip_prefix(k): (k, v) for k, v in state.items()}
    skipped = sorted(k for k in stripped if KNOWN_EXTRAS.match(k))
    mapped: dict[str, Tensor] = {}
    spelled: dict[str, str] = {}  # our key -> the key as the checkpoint spells it
    for key, (original, value) in stripped.items():
        if key not in skipped:
            ours = official_to_ours(key, cfg.num_gnn_layers)
            mapped[ours] = value
            spelled[ours] = original
    prefix = _checkpoint_prefix(list(state))
    load_state_strict(model, mapped, f"released checkpoint {path}", checkpoint_names=spelled,
                      spell_missing=lambda ours: prefix + ours_to_official(ours, cfg.num_gnn_layers))
    return model, LoadReport(cfg, "released-gsdt", skipped)


def save_checkpoint(model: GSDT, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Save weights with their configuration, so ``load_checkpoint`` needs no flags."""
    blob: dict[str, Any] = {
        "format": FORMAT_TAG,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    if extra:
        blob.update(extra)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, path)


def write_tracker_extras(src: str | Path, dst: str | Path, thresholds: dict[str, float]) -> None:
    """Copy checkpoint ``src`` to ``dst`` with the tracker thresholds stored in its configuration's extras.

    ``extras["tracker"]`` gets ``thresholds`` (names of ``gsdt_core.pipeline.TRACKER_KEYS``) and
    ``extras["det_thresh"]`` their ``det_thresh`` (what older readers take). Our checkpoint is copied as it is,
    every other key kept; a released GSDT checkpoint is written in our format (weights and configuration).

    Raises:
        FileNotFoundError: no ``src``. CheckpointError: ``src`` is not a checkpoint. ValueError: ``dst`` is
        ``src``, or ``thresholds`` has no ``det_thresh``.
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise FileNotFoundError(f"checkpoint {src} does not exist")
    if dst.exists() and dst.resolve() == src.resolve():
        raise ValueError(f"the tuned checkpoint must be a new file, not the input {src}")
    if "det_thresh" not in thresholds:
        raise ValueError(f"tracker thresholds need det_thresh, got {sorted(thresholds)}")
    values = {k: float(v) for k, v in thresholds.items()}
    blob: Any = read_torch_file(src)
    if isinstance(blob, dict) and blob.get("format") == FORMAT_TAG:
        config = dict(blob["config"])
        extras = dict(config.get("extras") or {})
        extras["tracker"] = values
        extras["det_thresh"] = values["det_thresh"]
        config["extras"] = extras
        ModelConfig.from_dict(config)  # still a configuration this version reads
        out = dict(blob)
        out["config"] = config
        dst.parent.mkdir(parents=True, exist_ok=True)
        torch.save(out, dst)
        return
    model, _ = load_checkpoint(src)
    model.config = model.config.replace(extras={**model.config.extras, "tracker": values,
                                                "det_thresh": values["det_thresh"]})
    save_checkpoint(model, dst)
