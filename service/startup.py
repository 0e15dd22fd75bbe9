"""What the server says it loaded, once at start-up: the model, its configuration, precision, device, settings.

An operator reading the log of a container should not have to guess which checkpoint answered, at which input size
and precision, or with which limits; API keys are never written (only how many there are).
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING, Any

from api_schemas import ModelInfo
from service.settings import Settings

if TYPE_CHECKING:
    from gsdt_core.pipeline import Engine

REDACTED = "<redacted>"


def redacted_settings(settings: Settings) -> dict[str, Any]:
    """The settings as JSON values, every API key replaced by ``<redacted>``."""
    values = settings.model_dump(mode="json")
    values["api_keys"] = [REDACTED] * len(settings.api_keys)
    url = settings.redis_url
    if url and "@" in url:  # redis://:password@host or redis://user:password@host
        scheme, _, rest = url.partition("://")
        values["redis_url"] = f"{scheme}://{REDACTED}@{rest.rsplit('@', 1)[1]}"
    return values


def model_summary(engine: Engine) -> dict[str, Any]:
    """Weights, network configuration, precision and device of a loaded engine (or of a stand-in for one:
    what it lacks is reported as unknown)."""
    config = getattr(engine, "config", None)
    summary: dict[str, Any] = {
        "weights": getattr(engine, "weights_description", "unknown"),
        "precision": getattr(engine, "precision_mode", "unknown"),
        "device": str(getattr(engine, "device", "unknown")),
    }
    if config is not None:
        summary.update(
            config=config.name,
            backbone=config.backbone.value,
            neck=config.neck.value,
            gnn_type=config.gnn_type.value,
            gnn_layers=config.num_gnn_layers,
            gnn_aggr=config.gnn_aggr,
            input_size=f"{config.input_width}x{config.input_height}",
            emb_dim=config.emb_dim,
        )
    return summary


def model_info(engine: Engine) -> ModelInfo:
    """``GET /v1/model``: :func:`model_summary` with the weights' fingerprint and the tracker's default
    thresholds."""
    summary = model_summary(engine)
    summary.pop("input_size", None)  # "WxH" for the log; (width, height) here
    config = getattr(engine, "config", None)
    defaults = getattr(engine, "stream_defaults", {})
    return ModelInfo(
        fingerprint=getattr(engine, "model_fingerprint", None),
        input_size=(int(config.input_width), int(config.input_height)) if config is not None else None,
        tracker_defaults={k: float(v) for k, v in defaults.items()},
        **summary,
    )


def log_startup(log: logging.Logger, settings: Settings, engine: Engine, torch_threads: int) -> None:
    model = model_summary(engine)
    log.info("model weights: %s", model["weights"])
    if "backbone" in model:
        log.info(
            "model config '%s': backbone %s (neck %s), GNN %s x %d layers (aggr %s), input %s, embedding %d",
            model["config"], model["backbone"], model["neck"], model["gnn_type"], model["gnn_layers"],
            model["gnn_aggr"], model["input_size"], model["emb_dim"],
        )
    log.info("precision %s on device %s, %d torch threads", model["precision"], model["device"], torch_threads)
    log.info("settings: %s", json.dumps(redacted_settings(settings), sort_keys=True, separators=(",", ":")))
    keys = len(settings.api_keys)
    auth = f"on ({keys} key{'' if keys == 1 else 's'})" if keys else "off"
    if settings.session_quota is not None:
        auth += f", at most {settings.session_quota} sessions per key"
    log.info("gsdt service ready: max_batch=%d, max_sessions=%d, authentication %s",
             settings.max_batch, settings.max_sessions, auth)
