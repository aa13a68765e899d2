"""The benchmark's baseline: a bare FastAPI ``async def`` endpoint returning a small pydantic
model, served by uvicorn as ``sim.bench.baseline:app`` beside the service."""

from __future__ import annotations

from fastapi import FastAPI
from pydantic import BaseModel

__all__ = ["TELEMETRY_OFF", "Item", "app"]

# FastAPI's native OpenTelemetry off, as the service runs by default (STRIDE_OPENTELEMETRY=false;
# tests/bench pins this equal to app.main.telemetry_config(False)), so the ratio compares the
# service's own work, not a configuration difference.
TELEMETRY_OFF = {"tracing": False, "metrics": False, "logs": False, "operation_spans": False}


class Item(BaseModel):
    id: int
    name: str
    value: float


app = FastAPI(telemetry=TELEMETRY_OFF)


@app.get("/item")
async def item() -> Item:
    return Item(id=1, name="baseline", value=0.5)
