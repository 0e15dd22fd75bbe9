"""The service's log configuration: uvicorn's text lines (``GSDT_LOG_FORMAT=text``, the default) or one JSON
object per line (``json``) for log collectors, with the request id of the request a line was logged in.

A JSON line: ``{"time": "2026-12-23T18:10:00.123Z", "level": "info", "logger": "service.app", "message": "...",
"request_id": "..."}``, plus ``exception`` (the traceback) where one was logged; access lines (logger
``uvicorn.access``) add ``client``, ``method``, ``path``, ``http_version`` and ``status``.
"""

from __future__ import annotations

import copy
import json
import logging
from datetime import UTC, datetime
from typing import Any

from uvicorn.config import LOGGING_CONFIG

from service.request_id import current_request_id

LOG_FORMATS = ("text", "json")


class JsonFormatter(logging.Formatter):
    """One JSON object per record (see the module docstring)."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        if record.name == "uvicorn.access" and isinstance(record.args, tuple) and len(record.args) == 5:
            client, method, path, http_version, status = record.args
            line["message"] = f"{method} {path} {status}"
            line.update(client=client, method=method, path=path, http_version=http_version, status=status)
        else:
            line["message"] = record.getMessage()
        request_id = current_request_id()
        if request_id is not None:
            line["request_id"] = request_id
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def log_config(level: str, log_format: str = "text") -> dict[str, Any]:
    """uvicorn's logging, and the service's and the model's loggers (``service.*``, ``gsdt_core.*``) on the same
    handler at ``level``: without them their records reach only Python's last-resort handler (warnings and up),
    so the start-up report and the sweeper's evictions were never printed. ``json``: every line a JSON object,
    access lines too (on stdout, as uvicorn's; the rest on stderr)."""
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format: expected one of {', '.join(LOG_FORMATS)}, got {log_format!r}")
    config = copy.deepcopy(LOGGING_CONFIG)
    for name in ("service", "gsdt_core"):
        config["loggers"][name] = {"handlers": ["default"], "level": level.upper(), "propagate": False}
    if log_format == "json":
        config["formatters"] = {"json": {"()": JsonFormatter}}
        for handler in config["handlers"].values():
            handler["formatter"] = "json"
    return config
