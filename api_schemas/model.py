"""``GET /v1/model``: what this replica runs."""

from __future__ import annotations

from pydantic import BaseModel, Field


class ModelInfo(BaseModel):
    """The weights, network and precision of the replica that answered.

    Replicas behind one load balancer should give the same ``fingerprint``: a session that moves between replicas
    of different weights has its tracks reset (its frame result says ``model_changed``)."""

    fingerprint: str | None = Field(
        description="SHA-256 of the weights (the same at every precision and device); null: not known"
    )
    weights: str = Field(description="the checkpoint loaded and its format")
    precision: str = Field(description="what the network runs at: fp32, bf16, bf16-mixed, int8, ...")
    device: str
    config: str | None = Field(default=None, description="the network configuration's name")
    backbone: str | None = None
    neck: str | None = None
    gnn_type: str | None = None
    gnn_layers: int | None = None
    gnn_aggr: str | None = None
    input_size: tuple[int, int] | None = Field(
        default=None, description="width, height of the model's network input (a session may run another)"
    )
    emb_dim: int | None = Field(default=None, description="length of the identity embeddings")
    tracker_defaults: dict[str, float] = Field(
        default_factory=dict,
        description="the thresholds a session gets for those it does not set (chosen on validation, stored with "
        "the weights)",
    )
