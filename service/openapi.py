"""The OpenAPI document: what FastAPI generates, made to say only what the service does.

- FastAPI adds a 422 ``HTTPValidationError`` response to every route with a parameter; this service's 422 bodies
  are :class:`api_schemas.ErrorBody` (``service.errors``), and most routes cannot answer 422 at all. Those
  generated entries are dropped: a route that can answer 422 documents it itself, with ``ErrorBody``.
- ``SessionOptions.layer`` is bounded by the loaded model (``0..num_gnn_layers``, checked when a session is
  opened): the document gets that ``maximum`` once the model is loaded.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

_GENERATED_422 = "#/components/schemas/HTTPValidationError"
_GENERATED_SCHEMAS = ("HTTPValidationError", "ValidationError")


def _drop_generated_422(schema: dict[str, Any]) -> None:
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            responses = operation.get("responses", {})
            content = responses.get("422", {}).get("content", {}).get("application/json", {})
            if content.get("schema", {}).get("$ref") == _GENERATED_422:
                del responses["422"]
    components = schema.get("components", {}).get("schemas", {})
    for name in _GENERATED_SCHEMAS:
        components.pop(name, None)


def _bound_layer(schema: dict[str, Any], num_layers: int) -> None:
    options = schema.get("components", {}).get("schemas", {}).get("SessionOptions", {})
    layer = options.get("properties", {}).get("layer", {})
    for choice in layer.get("anyOf", [layer]):
        if choice.get("type") == "integer":
            choice["maximum"] = num_layers
    if "description" in layer:
        layer["description"] += f" (this model: 0..{num_layers})"


def service_openapi(app: FastAPI) -> dict[str, Any]:
    """The document, built once the model is loaded (before that, without the model's layer bound)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    _drop_generated_422(schema)
    runtime = getattr(app.state, "runtime", None)
    if runtime is None:
        return schema
    _bound_layer(schema, int(runtime.engine.config.num_gnn_layers))
    app.openapi_schema = schema
    return schema
