"""Liveness, readiness and metrics (unauthenticated, as probes and scrapers expect)."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel
from sqlalchemy import text

from app.api.problems import ProblemResponse, problem, problem_responses
from app.db import Database
from app.db.migrate import current_revision, head_revision

router = APIRouter(tags=["operations"])


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    database: str
    revision: str | None
    head: str | None


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Ready,
    responses=problem_responses(503),
    summary="Readiness: the database answers and its schema is at the migrations' head",
)
def readyz(request: Request) -> Ready | ProblemResponse:
    db: Database = request.app.state.db
    head = head_revision()
    try:
        with db.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
            revision = current_revision(conn)
    except Exception as exc:
        return problem(request, 503, "database_unavailable", f"database unreachable: {type(exc).__name__}")
    if revision != head:
        return problem(
            request,
            503,
            "migrations_pending",
            f"schema at {revision!r}, migrations head is {head!r}",
            extra={"revision": revision, "head": head},
        )
    return Ready(status="ready", database=db.dialect_name, revision=revision, head=head)


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text exposition format."}},
    summary="Prometheus metrics",
)
def metrics(request: Request) -> Response:
    return Response(request.app.state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
