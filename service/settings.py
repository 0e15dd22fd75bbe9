"""Service settings, read from ``GSDT_*`` environment variables."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from gsdt_core.precision import DEFAULT_PRECISION_MODE

ENVELOPE_OVERHEAD = 4096  # bytes a msgpack envelope may add around one image


class Settings(BaseSettings):
    """Everything the tracking service can be told; every field has a ``GSDT_`` environment variable."""

    model_config = SettingsConfigDict(env_prefix="GSDT_", extra="ignore")

    weights: str | None = Field(default=None, description="checkpoint path; unset: the bundled model")
    device: str = Field(default="cpu", description="torch device, e.g. cpu or cuda:0")
    precision: str = Field(
        default=DEFAULT_PRECISION_MODE,
        description="network precision (the default is gsdt track's too): auto (int8 on a CPU where the light "
        "weights have their calibration artefact, else bf16 with fp32 heads where bf16 is fast, else fp32), "
        "fp32, bf16, bf16-mixed, fp16, fp16-mixed, int8 (the light backbone quantized; needs its calibration "
        "artefact)",
    )
    int8_calibration: str | None = Field(
        default=None,
        description="int8's calibration artefact (`gsdt quantize`); unset: W.int8.pt beside the weights W.pt",
    )
    warmup: bool = Field(default=True, description="run the network on grey frames before accepting requests")
    input_size: Annotated[tuple[int, int] | None, NoDecode] = Field(
        default=None, description="network input WIDTHxHEIGHT (multiples of 32) for every stream that sets none; "
        "unset or auto: per stream, the checkpoint's or smaller where the stream's people are taller than the model "
        "was trained on"
    )
    max_sessions: int = Field(default=64, ge=1, le=10_000)
    max_sessions_per_key: int | None = Field(
        default=None,
        ge=1,
        le=10_000,
        description="live sessions one API key may hold (with GSDT_API_KEYS only); unset: half of max_sessions "
        "when two or more keys are configured (no key can take every slot), none with a single key",
    )
    session_ttl_s: float = Field(default=300.0, gt=0.0, description="idle seconds before a session is evicted")
    sweep_interval_s: float = Field(default=5.0, gt=0.0, description="how often idle sessions are looked for")
    max_batch: int = Field(
        default=8, ge=1, le=256,
        description="frames (distinct sessions) per forward pass; unset: 2 on a CPU, 8 on a GPU",
    )
    max_batch_wait_ms: float = Field(
        default=5.0, ge=0.0, le=1000.0, description="how long the worker waits to fill a batch"
    )
    max_image_bytes: int = Field(default=16 * 1024 * 1024, ge=1024)
    max_image_pixels: int = Field(default=4096 * 2304, ge=64 * 64)
    min_image_side: int = Field(
        default=32,
        ge=1,
        le=1024,
        description="frames narrower or lower than this many pixels are refused (422): the backbone's coarsest map "
        "has a stride of 32, so a smaller frame is less than one cell of it, all upsampled padding",
    )
    ws_queue_size: int = Field(default=4, ge=1, le=1024, description="frames buffered per WebSocket stream")
    # 3 s: at ~35 ms a frame (the light model at 512x384 on 2 cores) 8 streams with full queues (4 frames and the
    # one in the step each) take ~1.4 s; within docker's 10 s stop timeout with uvicorn's graceful shutdown after
    drain_timeout_s: float = Field(
        default=3.0, ge=0.0, le=3600.0,
        description="on the first SIGTERM, how long attached WebSocket streams may take to answer the frames they "
        "received before they are closed (1012) with what they answered; keep it under the orchestrator's stop "
        "timeout (docker: 10 s) less uvicorn's graceful shutdown",
    )
    decode_threads: int | None = Field(
        default=None,
        ge=1,
        le=64,
        description="image decoding threads; unset: 1 where this process may run on 2 CPUs or fewer (a second "
        "decode thread there only competes with the network's threads), else 2",
    )
    resize_in_decoder: bool | None = Field(
        default=None,
        description="resize each frame to the network input on its decode thread, ahead of its batch; unset: "
        "on a GPU (where the step would wait on the host for it), off on a CPU (the same cores do it either way)",
    )
    torch_threads: int | None = Field(default=None, ge=1, description="torch intra-op threads; unset: torch's")
    api_keys: Annotated[tuple[str, ...], NoDecode] = Field(
        default=(), description="comma-separated keys; empty: no authentication"
    )
    cors_origins: Annotated[tuple[str, ...], NoDecode] = Field(
        default=(),
        description="comma-separated origins whose web pages may call the API from a browser (CORS), e.g. "
        "https://app.example.com,http://localhost:3000, or * for any; empty: same-origin pages only",
    )
    redis_url: str | None = Field(
        default=None,
        description="session store, e.g. redis://127.0.0.1:6379/0: every session's snapshot is written there after "
        "each frame, so any replica can carry it on; unset: sessions live in this process only",
    )
    redis_timeout_s: float = Field(
        default=0.5, gt=0.0, le=30.0, description="connect and command timeout of the session store"
    )
    redis_retry_s: float = Field(
        default=1.0, gt=0.0, le=60.0, description="how often the session store is pinged (and, while down, retried)"
    )
    redis_prefix: str = Field(default="gsdt:", description="prefix of the session store's keys")
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    log_level: str = "info"
    log_format: Literal["text", "json"] = Field(
        default="text", description="text: uvicorn's lines; json: one JSON object per line, with the request id"
    )

    @field_validator("redis_url", mode="before")
    @classmethod
    def _check_redis_url(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return None
            if not text.startswith(("redis://", "rediss://", "unix://")):
                raise ValueError(f"expected redis://HOST:PORT/DB, rediss://... or unix://PATH, got {text!r}")
            return text
        return value

    @field_validator("input_size", mode="before")
    @classmethod
    def _parse_size(cls, value: object) -> object:
        from gsdt_core.sizes import parse_input_size

        if isinstance(value, str):
            return None if not value.strip() else parse_input_size(value.replace(",", "x"), "GSDT_INPUT_SIZE")
        if isinstance(value, (tuple, list)):
            return parse_input_size(value, "GSDT_INPUT_SIZE")
        return value

    @field_validator("precision")
    @classmethod
    def _check_precision(cls, value: str) -> str:
        from gsdt_core.precision import PRECISION_MODES

        text = value.strip().lower()
        if text not in PRECISION_MODES:
            raise ValueError(f"expected one of {', '.join(PRECISION_MODES)}, got {value!r}")
        return text

    @field_validator("api_keys", mode="before")
    @classmethod
    def _parse_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return tuple(k.strip() for k in value.split(",") if k.strip())
        return value

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _parse_origins(cls, value: object) -> object:
        if isinstance(value, str):
            value = tuple(o.strip() for o in value.split(",") if o.strip())
        if isinstance(value, tuple | list):
            for origin in value:
                scheme, sep, rest = str(origin).partition("://")
                if origin != "*" and (scheme not in ("http", "https") or not sep or not rest or "/" in rest):
                    raise ValueError(f"expected origins such as https://app.example.com or http://localhost:3000 "
                                     f"(scheme and host, no path or trailing slash), or *; got {origin!r}")
            return tuple(value)
        return value

    @model_validator(mode="after")
    def _cpu_batch_default(self) -> "Settings":
        # Measured on a CPU (light model, int8, 2 cores of a Zen 5, the servers side by side, loads alternating:
        # README "Performance", "Two frames a forward pass"): two frames a forward pass cost 0.74x one's per frame
        # model-only, and the service gave 1.15-1.33x the frames/s of batch 1 with 4 and 16 streams (REST, REST 2
        # ahead, WebSocket 2 ahead), less server CPU a frame; four a pass gained nothing over two and cost latency.
        # Eight (an older fp32 model) had been slower than one: the activations leave the caches. A GPU needs the
        # larger batch.
        if "max_batch" not in self.model_fields_set and not self.device.startswith("cuda"):
            self.max_batch = 2
        return self

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    @property
    def session_quota(self) -> int | None:
        """The per-key session cap in force: None without keys (one anonymous tenant: the global cap alone)."""
        if not self.api_keys:
            return None
        if self.max_sessions_per_key is not None:
            return self.max_sessions_per_key
        return max(1, self.max_sessions // 2) if len(set(self.api_keys)) >= 2 else None

    @property
    def max_message_bytes(self) -> int:
        """Largest frame message (body or WebSocket message): an image plus envelope overhead."""
        return self.max_image_bytes + ENVELOPE_OVERHEAD
