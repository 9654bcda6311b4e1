"""The framework floor for benchmarks/api_load.py: the same route, body schema and server, doing no work.

``POST /v1/deletion-requests`` parses and validates the body with the service's own ``DeletionRequestCreate`` and
answers 202 with a small JSON body, without auth, database or broker. Served by uvicorn exactly like the API,
its requests per second are the most any endpoint of this stack can reach on the machine.
"""

from __future__ import annotations

from fastapi import FastAPI

from service.api.schemas import DeletionRequestCreate

app = FastAPI()


@app.post("/v1/deletion-requests", status_code=202)
async def accept(body: DeletionRequestCreate) -> dict[str, object]:
    return {"status": "accepted", "num_trajectories": len(body.trajectory_ids or [])}
