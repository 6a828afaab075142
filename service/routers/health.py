"""GET /healthz (process alive), /readyz (503 until the model is loaded) and /v1/model (metadata)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse

from service.deps import get_detector
from service.inference.detector import Detector
from service.errors import error_response
from service.schemas import ErrorResponse, Health, ModelDocument, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, summary="readiness: the model is loaded",
            responses={503: {"model": ErrorResponse, "description": "loading, or the load failed"}})
async def readyz(request: Request) -> Ready | JSONResponse:
    state = request.app.state
    detector = getattr(state, "detector", None)
    if detector is not None:
        if state.limiter.stalled():
            return error_response(503, "stalled", f"the queue is full and no request finished for "
                                                  f"{state.limiter.stall_s:g} s", headers={
                                      "Retry-After": str(state.settings.retry_after_s)})
        return Ready(status="ready", model=detector.info.name)
    load_error = getattr(state, "load_error", None)
    if load_error is not None:
        return error_response(503, "model_load_failed", load_error)
    return error_response(503, "model_not_ready", "the model is still loading",
                          headers={"Retry-After": str(state.settings.retry_after_s)})


@router.get("/v1/model", response_model=ModelDocument, summary="the served model's metadata",
            responses={503: {"model": ErrorResponse}})
async def model_document(detector: Detector = Depends(get_detector)) -> dict:
    return detector.info.public()
