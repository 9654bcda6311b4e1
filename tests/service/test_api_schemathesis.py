"""schemathesis against the app's own OpenAPI document, on PostgreSQL + Redis, with an admin API key and without one.

Every operation of the document gets generated requests (schemathesis' examples, coverage and fuzzing phases, one
test per operation and key), and sequences of calls follow the links schemathesis infers (the stateful tests);
the numbers of examples are bounded so the module takes about a minute of CPU. Each request is answered by the
real app (the same in-process app as the other API tests, on a database of its own holding a dataset, a model with
a version and a pending job, whose IDs replace the generated ones in about half the requests so the routes' logic
is reached, not only their 404s). Each answer must:

* not be a server error (5xx), have a documented status code, content type and headers, and match the response
  schema of its status (``not_a_server_error``, ``status_code_conformance``, ``content_type_conformance``,
  ``response_headers_conformance``, ``response_schema_conformance``);
* for a request that is valid by the schema, not be refused (``positive_data_acceptance``), except for the state a
  schema cannot express, each a precise problem type: a page token the service did not sign (400
  ``invalid-page-token``), a body field naming a resource that does not exist (422 ``unknown_reference``) or
  trajectory IDs no dataset or model holds, an upload whose *content* is not a dataset or checkpoint (422
  ``invalid-upload``), an ``Idempotency-Key`` sent before with another body (422), a tree size the audit log has
  not reached or a consistency proof's sizes in the wrong order (400 ``tree-size-out-of-range``), and a job that
  is no longer pending (409, which schemathesis allows).

The module's teardown prints the tally (cases, server errors, undocumented statuses, rejected valid requests). The
servers must be there: the fixtures fail (never skip) without PostgreSQL or Redis.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import uuid
import warnings
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.core.failures import FailureGroup
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    positive_data_acceptance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from service_support import PG_ADMIN_URL, REDIS_URL, _admin_execute
from test_api_support import Recorder, Tenant, add_model, make_tenant, npz_bytes

from service.api.app import create_app
from service.db import dispose_engines
from service.settings import Settings

with warnings.catch_warnings():
    from starlette.exceptions import StarletteDeprecationWarning

    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

MAX_EXAMPLES = 5
"""Fuzzed examples per operation and key (the coverage phase adds its deterministic cases on top)."""
STATEFUL_EXAMPLES = 15
"""Call sequences (of up to 4 calls) per key."""

# What a schema cannot express: the state a valid-looking request refers to. Each is a precise problem type.
_STATE_DEPENDENT = {
    (400, "/problems/invalid-page-token"),
    (422, "/problems/invalid-upload"),
    (422, "/problems/idempotency-key-reused"),  # the key was sent before with another (generated) body
    (422, "/problems/unknown-trajectories"),  # no dataset of the tenant holds the named IDs
    (422, "/problems/no-model-holds-trajectories"),  # or no model was trained on them
    (400, "/problems/tree-size-out-of-range"),  # a tree size the audit log has not reached (or first > second)
    (422, "/problems/callback-destination-refused"),  # a callback URL's host resolves (or not) per DNS, settings
    (422, "/problems/extension-out-of-range"),  # a deadline extension must fit the request's own received_at/due_at
}
_CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance,
           response_schema_conformance]

STATS: Counter[str] = Counter()


# The app is built at import: schemathesis makes one test per operation of its document when the module is
# collected. Building it connects to nothing; its database is created from the migrated template by ``api``.
_DB_NAME = f"rff_st_{uuid.uuid4().hex[:12]}"
_DATA_DIR = Path(tempfile.mkdtemp(prefix="rff-schemathesis-"))
_CONFIG = Settings(env="test", data_dir=_DATA_DIR / "svc", database_url=PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + _DB_NAME,
                   broker_url=REDIS_URL, artifact_root=_DATA_DIR / "artifacts",
                   secret_key="test-secret-key-of-sufficient-length-000", api_audit_chainer=False)
_APP = create_app(_CONFIG, enqueue=Recorder())


async def _without_lifespan(scope: Any, receive: Any, send: Any) -> None:
    """The app, its lifespan left to ``api`` (which runs it once for the module: schemathesis would start and end
    it around each test, and an app's lifespan, like a server's, runs once)."""
    if scope["type"] != "lifespan":
        await _APP(scope, receive, send)
        return
    while True:
        message = await receive()
        if message["type"] == "lifespan.startup":
            await send({"type": "lifespan.startup.complete"})
        elif message["type"] == "lifespan.shutdown":
            await send({"type": "lifespan.shutdown.complete"})
            return


# The document as the app serves it, taken without a request (which would start the app during collection).
schema = schemathesis.openapi.from_dict(json.loads(json.dumps(_APP.openapi())))
schema.app = _without_lifespan
schema.location = "/openapi.json"


class Api:
    def __init__(self, client: TestClient, tenant: Tenant, ids: dict[str, Any]) -> None:
        self.client, self.tenant, self.ids = client, tenant, ids


@pytest.fixture(scope="module")
def api(pg_template: str) -> Iterator[Api]:
    """The app's database (a copy of the migrated template) with a tenant, a dataset, a model with a version and
    a pending training job, and the app's lifespan for the whole module. Fails if PostgreSQL (``pg_template``) or
    Redis is not reachable."""
    import redis

    try:
        redis.Redis.from_url(REDIS_URL).ping()
    except Exception as exc:
        pytest.fail(f"Redis is required at {REDIS_URL} and is not reachable: {exc}")
    _admin_execute(f'CREATE DATABASE "{_DB_NAME}" TEMPLATE "{pg_template}"')
    try:
        with TestClient(_APP, raise_server_exceptions=False) as client:  # the app's lifespan, for the module
            yield _seeded(client)
        print(f"\nschemathesis: {STATS['cases']} cases, {STATS['server_errors']} server errors, "
              f"{STATS['undocumented']} undocumented status codes, {STATS['rejected_valid']} valid requests "
              f"rejected, {STATS['state_dependent']} refused for state the schema cannot express")
    finally:
        dispose_engines()
        _admin_execute(f'DROP DATABASE IF EXISTS "{_DB_NAME}" WITH (FORCE)')
        shutil.rmtree(_DATA_DIR, ignore_errors=True)


def _seeded(client: TestClient) -> Api:
    """A tenant, a dataset, a model with a version and a pending training job, through the app."""
    tenant = make_tenant(_CONFIG)
    r = client.post("/v1/datasets", headers=tenant.headers("operator"), data={"format": "npz", "name": "st"},
                    files={"file": ("st.npz", npz_bytes(_DATA_DIR, ["st/a", "st/b", "st/c"], tasks=[0, 1, 1]))})
    assert r.status_code == 201, r.text
    dataset = r.json()
    model_id, version_id = add_model(_CONFIG, tenant, "st-model", dataset["latest_version"]["id"], _DATA_DIR)
    r = client.post(f"/v1/models/{model_id}/train", headers=tenant.headers("operator"),
                    json={"dataset_version_id": dataset["latest_version"]["id"], "steps": 1})
    assert r.status_code == 202, r.text
    ids = {"dataset_id": dataset["id"], "model_id": model_id, "version_id": version_id, "job_id": r.json()["id"],
           "trajectory_ids": ["st/a", "st/b", "st/c"]}
    return Api(client, tenant, ids)


def _use_existing_ids(case: Any, api: Api) -> None:
    """Every other request names the seeded resources instead of generated IDs (deterministically, by the case's
    content), so the routes get past their lookups."""
    params = case.path_parameters or {}
    digest = hashlib.sha256(repr((sorted(params.items()), case.body)).encode()).digest()[0]
    if digest % 2:
        return
    for name in ("dataset_id", "model_id", "version_id", "job_id"):
        if name in params:
            params[name] = api.ids[name]
    body = case.body
    if isinstance(body, dict) and isinstance(body.get("trajectory_ids"), list) and body["trajectory_ids"]:
        body["trajectory_ids"] = api.ids["trajectory_ids"][: len(body["trajectory_ids"])]


def _state_dependent(response: Any) -> bool:
    """A refusal of a schema-valid request for what the schema cannot express (see the module docstring)."""
    try:
        body = response.json()
    except ValueError:
        return False
    if not isinstance(body, dict):
        return False
    if (response.status_code, body.get("type")) in _STATE_DEPENDENT:
        return True
    errors = body.get("errors") or []
    return (response.status_code == 422 and bool(errors)
            and all(isinstance(e, dict) and e.get("type") == "unknown_reference" for e in errors))


def _run(case: Any, api: Api, headers: dict[str, str]) -> None:
    _use_existing_ids(case, api)
    _check(case, case.call(headers=headers), headers)


def _check(case: Any, response: Any, headers: dict[str, str]) -> None:
    STATS["cases"] += 1
    if response.status_code >= 500:
        STATS["server_errors"] += 1
    documented = case.operation.definition.raw.get("responses", {})
    # (A case may try a method the path does not serve, which must answer 405: that is no undocumented status.)
    if case.method.upper() == case.operation.method.upper() and str(response.status_code) not in documented:
        STATS["undocumented"] += 1
    case.validate_response(response, checks=_CHECKS, headers=headers)
    try:
        case.validate_response(response, checks=[positive_data_acceptance], headers=headers)
    except (AssertionError, FailureGroup):
        if not _state_dependent(response):
            STATS["rejected_valid"] += 1
            raise
        STATS["state_dependent"] += 1


_SETTINGS = settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                     suppress_health_check=list(HealthCheck))


@schema.parametrize()
@_SETTINGS
def test_with_an_admin_key(case: Any, api: Api) -> None:
    _run(case, api, api.tenant.headers("admin"))


@schema.parametrize()
@_SETTINGS
def test_without_a_key(case: Any, api: Api) -> None:
    _run(case, api, {})


@pytest.mark.parametrize("scope", ["admin", None])
def test_stateful_sequences(api: Api, scope: str | None) -> None:
    """Sequences of calls along the links schemathesis infers (a created resource's ID used by the next call)."""
    headers = api.tenant.headers(scope) if scope else {}

    class Workflow(schema.as_state_machine()):  # type: ignore[misc]
        def call(self, case: Any, **kwargs: Any) -> Any:
            _use_existing_ids(case, api)
            return case.call(headers=headers, **kwargs)

        def validate_response(self, response: Any, case: Any, additional_checks: Any = None, **kwargs: Any) -> None:
            _check(case, response, headers)

    Workflow.run(settings=settings(max_examples=STATEFUL_EXAMPLES, stateful_step_count=4, deadline=None,
                                   derandomize=True, database=None, suppress_health_check=list(HealthCheck)))


def test_the_document_covers_every_route() -> None:
    # The parametrized tests run what the document lists; this makes sure it lists every route of the app.
    from fastapi.routing import APIRoute

    from service.api.app import _api_routes

    documented = {(method.upper(), path) for path, ops in schema.raw_schema["paths"].items() for method in ops}
    served = {(m, r.path_format) for r in _api_routes() if isinstance(r, APIRoute) and r.include_in_schema
              for m in r.methods}
    assert served <= documented, served - documented
