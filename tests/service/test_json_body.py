"""service.api.json_body: a body validated by the route answers as FastAPI's declared body parameter does."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.json_body import json_body
from service.api.schemas import DeletionRequestCreate
from service.problems import install_problem_handlers
from service.settings import Settings


def _twin_app() -> FastAPI:
    app = FastAPI()
    install_problem_handlers(app)

    @app.post("/declared")
    async def declared(body: DeletionRequestCreate) -> dict[str, Any]:
        return body.model_dump(mode="json")

    @app.post("/own")
    async def own(request: Request) -> dict[str, Any]:
        return (await json_body(request, DeletionRequestCreate)).model_dump(mode="json")

    return app


_BODIES = {
    "valid": (b'{"trajectory_ids": ["a", "b"], "reason": "gdpr"}', "application/json"),
    "valid-plus-json": (b'{"trajectory_ids": ["a"], "reason": "r"}', "application/merge-patch+json; charset=utf-8"),
    "no-content-type": (b'{"trajectory_ids": ["a"], "reason": "r"}', None),
    "empty": (b"", "application/json"),
    "malformed": (b'{"trajectory_ids": ["a"], "reason": ', "application/json"),
    "trailing-garbage": (b'{"reason": "r", "trajectory_ids": ["a"]} x', "application/json"),
    "not-an-object": (b'["a"]', "application/json"),
    "wrong-types": (b'{"trajectory_ids": [1], "reason": 2, "method": "nope"}', "application/json"),
    "extra-field": (b'{"trajectory_ids": ["a"], "reason": "r", "colour": "red"}', "application/json"),
    "nan-in-config": (b'{"trajectory_ids": ["a"], "reason": "r", "method_config": {"lr": NaN}}', "application/json"),
    "text-plain": (b'{"trajectory_ids": ["a"], "reason": "r"}', "text/plain"),
}


@pytest.mark.parametrize("name", list(_BODIES))
def test_the_same_answer_as_a_declared_body(name: str) -> None:
    raw, content_type = _BODIES[name]
    headers = {} if content_type is None else {"Content-Type": content_type}
    with TestClient(_twin_app()) as client:
        declared = client.post("/declared", content=raw, headers=headers)
        own = client.post("/own", content=raw, headers=headers)
    assert own.status_code == declared.status_code
    assert own.headers["content-type"] == declared.headers["content-type"]
    if declared.status_code == 200:
        assert own.json() == declared.json()
        return
    mine, theirs = own.json(), declared.json()
    # The instance is the path, which differs; pydantic's JSON mode names JSON's types ("array", not "list").
    assert mine["instance"] == "/own" and theirs["instance"] == "/declared"
    for problem in (mine, theirs):
        problem.pop("instance")
    if name == "wrong-types":
        assert [e["location"] for e in mine["errors"]] == [e["location"] for e in theirs["errors"]]
        assert [e["type"] for e in mine["errors"]] == [e["type"] for e in theirs["errors"]]
    else:
        assert mine == theirs


def test_malformed_json_is_located_in_the_body() -> None:
    with TestClient(_twin_app()) as client:
        problem = client.post("/own", content=b'{"reason": "r",', headers={"Content-Type": "application/json"}).json()
    assert problem["status"] == 400 and problem["type"] == "/problems/malformed-json"
    assert problem["errors"][0]["location"] == ["body", 15] and "character 15" in problem["detail"]


def test_a_list_given_for_the_ids_is_named_in_json_words() -> None:
    with TestClient(_twin_app()) as client:
        problem = client.post("/own", json={"trajectory_ids": "a", "reason": "r"}).json()
    assert problem["status"] == 422
    assert problem["errors"] == [{"location": ["body", "trajectory_ids"], "field": "trajectory_ids",
                                  "pointer": "#/trajectory_ids", "message": "Input should be a valid array",
                                  "type": "list_type"}]


def test_the_deletion_route_documents_its_body_header_and_security(tmp_path) -> None:  # type: ignore[no-untyped-def]
    app = create_app(Settings(env="test", database_url=f"sqlite:///{tmp_path / 'db.sqlite'}", secret_key="s" * 40))
    doc = app.openapi()
    operation = doc["paths"]["/v1/deletion-requests"]["post"]
    schema_ref = operation["requestBody"]["content"]["application/json"]["schema"]["$ref"]
    assert operation["requestBody"]["required"] is True
    component = doc["components"]["schemas"][schema_ref.rsplit("/", 1)[1]]
    assert set(component["required"]) == {"reason"}
    assert set(component["properties"]) == set(DeletionRequestCreate.model_fields)
    # Nested models are components too, every reference resolves.
    selector_ref = next(part["$ref"] for part in component["properties"]["selector"]["anyOf"] if "$ref" in part)
    assert selector_ref.rsplit("/", 1)[1] in doc["components"]["schemas"]
    assert [p["name"] for p in operation["parameters"]] == ["Idempotency-Key"]
    assert operation["security"] == [{"BearerKey": []}, {"ApiKeyHeader": []}]
