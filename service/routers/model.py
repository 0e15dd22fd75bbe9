"""``/v1/model``: the weights, network and precision this replica runs."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api_schemas import ModelInfo
from service.deps import Authorized, ResultFormatDep, RuntimeDep
from service.responses import UNAUTHORIZED_DOC, encode, negotiated_doc

router = APIRouter(prefix="/v1/model", tags=["model"], dependencies=[Authorized])


@router.get(
    "",
    response_model=ModelInfo,
    summary="The model this replica runs (compare fingerprints across replicas)",
    responses={200: negotiated_doc(ModelInfo, "the loaded model"), 401: UNAUTHORIZED_DOC},
)
async def get_model(runtime: RuntimeDep, fmt: ResultFormatDep) -> Response:
    return encode(runtime.model, fmt)
