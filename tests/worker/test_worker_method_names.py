"""Names the API and the worker must agree on: the unlearning methods (the API repeats them because importing the
registry would import torch; a mismatch would accept a method the worker cannot run, or refuse one it can) and
the problem types a job can end with (each must be documented at /problems/<slug>)."""

from rff_core.unlearning import available_methods
from service.api.schemas import UNLEARNING_METHODS


def test_api_method_names_are_the_registry() -> None:
    assert sorted(UNLEARNING_METHODS) == sorted(available_methods())


def test_every_job_problem_type_is_documented_by_the_api(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    import warnings

    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from worker.problems import JOB_PROBLEMS, problem

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        client = TestClient(create_app(sqlite_settings, enqueue=lambda s, j: None))
    for slug, title in JOB_PROBLEMS.items():
        uri = problem(slug, "x")["type"]
        answer = client.get(uri)
        assert answer.status_code == 200, (slug, answer.text)
        assert answer.json()["title"] == title
