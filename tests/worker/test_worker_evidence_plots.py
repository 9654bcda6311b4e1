"""Evidence plots from a real run (PostgreSQL + Redis, jobs run by the worker's own code in this process): a tiny
agent trained by a train job (its membership reference set with it) is unlearned by an RFF job with the
membership audit and 1-episode HalfCheetah evaluations; the job's result names its plots, each is a PNG in the
artifact store that the API serves (``GET /v1/jobs/{id}/plots/{name}.png``, ETag, 304) and
``service.evidence.read_plot`` reads — to the job's tenant only, 404 for another tenant or an unknown name — and
the garbage collector keeps. A second job whose figure cannot be drawn still succeeds, that plot absent.

Budgets are tiny (3 training steps, 4 references × 2 steps, 4 RFF steps); what is asserted is which plots exist
and that they are valid images, never what they look like.
"""

from __future__ import annotations

import io
import uuid
from collections.abc import Iterator
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient
from PIL import Image
from service_support import REDIS_URL, TINY_REFERENCES, _admin_execute, _pg_url
from worker_harness import TINY_AGENT, add_train_job, add_unlearn_job, job_row, seed, tiny_dataset, unlearn_config
from worker_harness import worker_settings as harness_settings

from service.api.app import create_app
from service.auth import create_api_key
from service.db import dispose_engines, session_scope
from service.evidence import read_plot
from service.lineage import collect_garbage
from service.settings import Settings
from service.storage import ArtifactStore
from worker.runner import run_job


@pytest.fixture(scope="module")
def run(pg_template: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("plots")
    name = f"rff_plots_{uuid.uuid4().hex[:10]}"
    _admin_execute(f'CREATE DATABASE "{name}" TEMPLATE "{pg_template}"')
    redis.Redis.from_url(REDIS_URL).flushdb()
    try:
        base = Settings(env="test", data_dir=tmp / "svc", database_url=_pg_url(name), broker_url=REDIS_URL,
                        artifact_root=tmp / "artifacts", secret_key="test-secret-key-of-sufficient-length-000",
                        **TINY_REFERENCES)
        settings = harness_settings(base)
        data = tiny_dataset(obs_dim=17, act_dim=6)  # HalfCheetah's dimensions: the evaluations roll out for real
        seeded = seed(settings, with_model_version=False, data=data)
        holdout_seed = next(k for k in range(100) if not set(data.split_holdout(0.25, k).holdout_ids) & {"traj-01"})
        train_id = add_train_job(settings, seeded, {"steps": 3, "holdout": 0.25, "holdout_seed": holdout_seed,
                                                   "agent_overrides": {**TINY_AGENT, "eval_candidates": 2}})
        assert run_job(settings, train_id).action == "succeeded", job_row(settings, train_id).error
        _, job_id = add_unlearn_job(settings, seeded, ["traj-01"], config=unlearn_config(eval_episodes=1))
        done = run_job(settings, job_id)
        assert done.action == "succeeded", job_row(settings, job_id).error
        with session_scope(settings) as s:
            _, auditor = create_api_key(s, settings, tenant_id=seeded.tenant_id, name="auditor", scopes=["auditor"],
                                        actor="test")
        other = seed(settings, with_model_version=False)
        with session_scope(settings) as s:
            _, stranger = create_api_key(s, settings, tenant_id=other.tenant_id, name="other", scopes=["auditor"],
                                         actor="test")
        client = TestClient(create_app(settings, enqueue=lambda *_: None), raise_server_exceptions=False)
        yield {"settings": settings, "seeded": seeded, "job_id": job_id, "job": job_row(settings, job_id),
               "client": client, "auditor": {"Authorization": f"Bearer {auditor}"},
               "stranger": {"Authorization": f"Bearer {stranger}"}, "other_tenant": other.tenant_id,
               "follow_up": done.send}
    finally:
        dispose_engines()
        _admin_execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        redis.Redis.from_url(REDIS_URL).flushdb()


def _decoded(data: bytes) -> Image.Image:
    image = Image.open(io.BytesIO(data))
    image.load()  # decodes every pixel: a truncated or corrupt image fails here
    return image


def test_the_jobs_result_lists_its_plots_and_the_store_holds_them(run: dict[str, Any]) -> None:
    job = run["job"]
    plots = job.result["plots"]
    # RFF (Fisher weights), the membership audit (the verdict's scores) and evaluations (returns); HalfCheetah is
    # one task, so no behaviour-level visitation densities
    assert set(plots) == {"membership", "returns", "fisher"}, job.result.get("plots")
    store = ArtifactStore.from_settings(run["settings"])
    for digest in plots.values():
        assert store.read_png(digest)[:8] == b"\x89PNG\r\n\x1a\n"
    assert job.result["verdict"]["membership"]["verdict"]  # the figure's numbers came from a real verdict
    # the plots are referenced blobs: the garbage collector keeps them however old they are
    with session_scope(run["settings"]) as s:
        collect_garbage(s, store, min_age_s=0.0)
    assert all(store.exists(d) for d in plots.values())


def test_the_api_serves_each_plot_as_a_png_with_an_etag(run: dict[str, Any]) -> None:
    client, job_id = run["client"], run["job_id"]
    view = client.get(f"/v1/jobs/{job_id}", headers=run["auditor"])
    assert view.status_code == 200, view.text
    links = view.json()["plots"]
    assert links == {name: f"/v1/jobs/{job_id}/plots/{name}.png" for name in ("membership", "returns", "fisher")}
    for name, url in links.items():
        r = client.get(url, headers=run["auditor"])
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", (name, r.text[:200])
        image = _decoded(r.content)
        assert image.format == "PNG" and 400 <= image.width <= 1600 and 250 <= image.height <= 1000, image.size
        assert 5_000 < len(r.content) < 500_000
        etag = r.headers["etag"]
        again = client.get(url, headers={**run["auditor"], "If-None-Match": etag})
        assert again.status_code == 304 and not again.content


def test_another_tenant_and_unknown_names_get_404(run: dict[str, Any]) -> None:
    client, job_id = run["client"], run["job_id"]
    r = client.get(f"/v1/jobs/{job_id}/plots/returns.png", headers=run["stranger"])
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["status"] == 404 and "plot" not in r.json().get("resource", "")  # the job itself is not found
    for name in ("visitation", "nonsense", "..%2Freturns"):
        r = client.get(f"/v1/jobs/{job_id}/plots/{name}.png", headers=run["auditor"])
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json", (name, r.text)
    r = client.get("/v1/jobs/00000000-0000-0000-0000-000000000000/plots/returns.png", headers=run["auditor"])
    assert r.status_code == 404
    assert client.get(f"/v1/jobs/{job_id}/plots/returns.png").status_code == 401


def test_read_plot_is_the_dashboards_reader(run: dict[str, Any]) -> None:
    settings, job_id, tenant = run["settings"], run["job_id"], run["seeded"].tenant_id
    with session_scope(settings) as s:
        data = read_plot(s, tenant, job_id, "membership")
        assert data is not None and _decoded(data).format == "PNG"
        assert read_plot(s, run["other_tenant"], job_id, "membership") is None
        assert read_plot(s, tenant, job_id, "visitation") is None  # the job has no such plot
        assert read_plot(s, tenant, job_id, "unknown") is None
        assert read_plot(s, tenant, "no-such-job", "membership") is None


def test_a_plot_that_cannot_be_drawn_leaves_the_job_succeeding_without_it(run: dict[str, Any],
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import rff_core.evidence_plots as plots

    def broken(*_: Any, **__: Any) -> Any:
        raise RuntimeError("the figure cannot be drawn")

    monkeypatch.setattr(plots, "fisher_figure", broken)
    settings = run["settings"]
    for follow_up in run["follow_up"]:  # the new version's reference set, which the next request waits for
        assert run_job(settings, follow_up).action == "succeeded"
    _, job_id = add_unlearn_job(settings, run["seeded"], ["traj-02"], config=unlearn_config())
    assert run_job(settings, job_id).action == "succeeded", job_row(settings, job_id).error
    job = job_row(settings, job_id)
    assert job.status == "succeeded" and set(job.result["plots"]) == {"membership"}  # no evaluation: no returns
    r = run["client"].get(f"/v1/jobs/{job_id}/plots/fisher.png", headers=run["auditor"])
    assert r.status_code == 404 and "available: membership" in r.json()["detail"]
