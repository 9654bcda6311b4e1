"""The dashboard in a real headless Chromium (Debian's ``chromium`` package, driven by Playwright with that
executable: no browser download) against ``rff serve`` — the embedded default, with its real worker.

One served instance and one browser for the module: sign in with the keyboard, find a request by its external ID,
watch its unlearning job go from running to succeeded on the request page without a reload, open the certificate
and see its verification pass (and download it), and see another tenant's request answer "not found". The last
test takes a screenshot of each main page at 1280×800 and one at phone width; with ``RFF_UPDATE_SCREENSHOTS=1`` it
writes them to docs/screenshots/ (what the README shows).

Chromium missing is a failure, not a skip: ``make test`` and ``.ci/run`` install it (``apt-get install chromium``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from service_support import cheetah_dataset, free_port

from rff_core.data.formats import to_npz
from service.serve import stop_process_groups, wait_ready

ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = ROOT / "docs" / "screenshots"
pytestmark = pytest.mark.slow

UNLEARN_CONFIG = {"steps": 150, "fisher_batches": 2, "fisher_batch_size": 16, "tau_batches": 1, "td_warmup_steps": 2}
"""Small, but enough that the job is seen running for a few polls."""


def chromium_path() -> str:
    """Debian's chromium (``RFF_CHROMIUM`` overrides); a failure when absent, never a skip."""
    path = os.environ.get("RFF_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        pytest.fail("no chromium on PATH: install Debian's package (apt-get install -y chromium), as make test and "
                    ".ci/run do; the browser tests never download a browser")
    return path


def _create_key(env: dict[str, str], tenant: str, scopes: str) -> str:
    out = subprocess.run([sys.executable, "-m", "service.serve", "create-key", "--tenant", tenant, "--scopes", scopes],
                         cwd=ROOT, env=env, check=True, capture_output=True, text=True).stdout
    return out.split()[-1]


def _wait_job(client: httpx.Client, location: str, timeout_s: float = 300) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while (job := client.get(location).json())["status"] not in ("succeeded", "failed", "cancelled"):
        assert time.monotonic() < deadline, job
        time.sleep(0.5)
    return job


def _upload(client: httpx.Client, tmp: Path, prefix: str, seed: int) -> dict[str, Any]:
    npz = to_npz(cheetah_dataset(prefix, seed), tmp / f"{prefix}.npz")
    with open(npz, "rb") as fh:
        r = client.post("/v1/datasets", data={"format": "npz", "name": prefix, "env_id": "halfcheetah"},
                        files={"file": (npz.name, fh, "application/octet-stream")})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``rff serve`` with a trained tiny model in tenant "dash", and a finished request in tenant "other"."""
    chromium_path()  # before the minutes of setup
    tmp = tmp_path_factory.mktemp("dashboard-e2e")
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFF_")}
    env.update({"RFF_DATA_DIR": str(tmp / "svc"), "RFF_ENV": "development", "RFF_WORKER_THREADS": "1",
                "RFF_DEVICE": "cpu", "RFF_EVAL_EPISODES": "0", "RFF_AUDIT_SHADOW_COUNT": "1",
                "RFF_AUDIT_SHADOW_STEPS": "2", "RFF_AUDIT_REFERENCE_COUNT": "4", "RFF_AUDIT_REFERENCE_STEPS": "2",
                "RFF_DASHBOARD_POLL_S": "0.5"})
    proc = subprocess.Popen([sys.executable, "-m", "service.serve", "serve", "--port", str(port)], cwd=ROOT, env=env,
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        try:
            wait_ready(url, proc, 90)
        except RuntimeError as exc:
            log = proc.stderr.read().decode()[-3000:] if proc.poll() is not None else ""  # type: ignore[union-attr]
            pytest.fail(f"rff serve did not become ready: {exc}\n{log}")
        admin = _create_key(env, "dash", "admin")
        reader = _create_key(env, "dash", "auditor,requester")
        other_admin = _create_key(env, "other", "admin")
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {admin}"}, timeout=30) as client:
            ds = _upload(client, tmp, "arm-3", 3)
            model = client.post("/v1/models", json={"name": "arm-policy"}).json()
            r = client.post(f"/v1/models/{model['id']}/train", json={
                "dataset_version_id": ds["latest_version"]["id"], "steps": 6,
                "agent_overrides": {"hidden_dim": 16, "batch_size": 16}})
            assert r.status_code == 202, r.text
            assert _wait_job(client, r.headers["location"])["status"] == "succeeded"
            _upload(client, tmp, "raw-1", 1)  # data no model is trained on: a request on it is a quick purge
            r = client.post("/v1/deletion-requests", json={"trajectory_ids": ["raw-1/run-1"], "reason": "withdrawn",
                                                           "external_id": "DSR-2026-0041"})
            assert r.status_code == 202, r.text
            found = r.json()["request_id"]
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {other_admin}"}, timeout=30) as other:
            _upload(other, tmp, "ops-9", 9)
            r = other.post("/v1/deletion-requests", json={"trajectory_ids": ["ops-9/run-1"], "reason": "theirs",
                                                          "external_id": "OTHER-TENANT-1"})
            assert r.status_code == 202, r.text
            other_request = r.json()["request_id"]
        yield {"url": url, "admin": admin, "reader": reader, "model_id": model["id"], "found": found,
               "other_request": other_request, "data_dir": tmp / "svc"}
    finally:
        stop_process_groups([proc], 60.0)


@pytest.fixture(scope="module")
def browser(served: dict[str, Any]) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=chromium_path(), args=["--no-sandbox"])
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture(scope="module")
def page(browser: Any, served: dict[str, Any]) -> Iterator[Any]:
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=served["url"],
                                  accept_downloads=True)
    context.set_default_timeout(30_000)
    tab = context.new_page()
    yield tab
    context.close()


@pytest.fixture(scope="module")
def unlearning(served: dict[str, Any]) -> dict[str, Any]:
    """A deletion request (external ID DSR-2026-0042) on the trained model, submitted when the first test that
    needs it starts (the watching one): its job runs while the page is open."""
    with httpx.Client(base_url=served["url"], headers={"Authorization": f"Bearer {served['admin']}"},
                      timeout=30) as client:
        r = client.post("/v1/deletion-requests", json={
            "trajectory_ids": ["arm-3/run-1"], "reason": "GDPR Art. 17: operator 3 withdrew consent",
            "model_id": served["model_id"], "external_id": "DSR-2026-0042", "method_config": UNLEARN_CONFIG})
        assert r.status_code == 202, r.text
        return {"request_id": r.json()["request_id"], "job_id": r.json()["jobs"][0]["id"]}


def test_sign_in_and_find_a_request_by_external_id(page: Any, served: dict[str, Any]) -> None:
    page.goto("/dashboard/requests")
    assert "/dashboard/sign-in" in page.url  # not signed in: sent to the sign-in page
    page.get_by_label("API key").fill(served["reader"])
    page.keyboard.press("Enter")  # the form submits from the keyboard
    page.wait_for_url("**/dashboard/requests")
    _keyboard_and_labels(page)
    page.get_by_label("External ID or trajectory ID").fill("DSR-2026-0041")
    page.get_by_role("button", name="Apply").click()
    page.wait_for_url("**q=DSR-2026-0041**")
    rows = page.locator("table.requests tbody tr")
    assert rows.count() == 1
    text = rows.first.inner_text()
    assert "days left" in text or "completed" in text  # the deadline in words, not only in colour
    rows.first.get_by_role("link", name="DSR-2026-0041").click()
    page.wait_for_url(f"**/dashboard/requests/{served['found']}")
    assert page.get_by_role("heading", level=1).inner_text() == "Request DSR-2026-0041"


def _keyboard_and_labels(page: Any) -> None:
    """The first Tab reaches the skip link, which moves the focus to the content; every visible form control has
    a label; nothing is wider than the 1280-pixel window."""
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.textContent") == "Skip to content"
    page.keyboard.press("Enter")
    assert page.evaluate("document.activeElement.id") == "main"
    unlabelled = page.evaluate("""[...document.querySelectorAll('input:not([type=hidden]), select')]
        .filter(el => !el.id || !document.querySelector(`label[for="${el.id}"]`)).length""")
    assert unlabelled == 0
    assert page.evaluate("document.documentElement.scrollWidth") <= 1280


def test_the_job_goes_from_running_to_succeeded_without_a_reload(page: Any, unlearning: dict[str, Any]) -> None:
    page.goto(f"/dashboard/requests/{unlearning['request_id']}")
    page.evaluate("window.__rffNoReload = true")
    status = page.locator(f'tr[data-job-id="{unlearning["job_id"]}"] [data-field="status"]')
    seen = {status.inner_text()}
    deadline = time.monotonic() + 300
    while "succeeded" not in seen:
        assert time.monotonic() < deadline, seen
        assert "failed" not in seen, seen
        page.wait_for_timeout(100)
        seen.add(status.inner_text())
    assert "running" in seen, f"the page never showed the job running: {seen}"
    assert page.evaluate("window.__rffNoReload === true")  # the same document: updated in place
    progress = page.locator(f'tr[data-job-id="{unlearning["job_id"]}"] [data-field="percent"]')
    assert progress.inner_text() == "100%"
    # once finished, the outcome section was swapped in: the verdict and the certificate link, still no reload
    page.locator("#certificate-link").wait_for(timeout=30_000)
    assert page.locator("#outcome .verdict").count() >= 1
    # the worker's evidence pictures, served from the artifact store, decoded by the browser
    picture = page.locator('#outcome img[alt^="membership evidence plot"]')
    picture.scroll_into_view_if_needed()
    page.wait_for_function("img => img.complete && img.naturalWidth > 100", arg=picture.element_handle(),
                           timeout=30_000)
    assert page.evaluate("window.__rffNoReload === true")


def test_the_certificate_opens_and_verifies(page: Any, unlearning: dict[str, Any], tmp_path: Path) -> None:
    page.goto(f"/dashboard/requests/{unlearning['request_id']}")
    page.locator("#certificate-link").click()
    page.wait_for_url("**/certificate")
    assert "Verification passed" in page.locator(".verification").first.inner_text()
    results = page.locator("table.checks tbody td.pass")
    assert results.count() >= 6 and page.locator("table.checks td.fail").count() == 0
    with page.expect_download() as info:
        page.get_by_role("link", name="Download the verifiable certificate (JSON)").click()
    saved = tmp_path / "certificate.json"
    info.value.save_as(saved)
    doc = json.loads(saved.read_text())
    assert doc["format"] == "rff-verifiable-certificate/1"
    assert doc["certificate"]["deletion_request"]["id"] == unlearning["request_id"]


def test_the_demos_dashboard_check_signs_in_and_finds_the_request(served: dict[str, Any]) -> None:
    """What ``make demo`` does before it prints the dashboard's URL and key (service.demo.dashboard_check)."""
    from service.demo import dashboard_check

    seen = dashboard_check(served["url"], served["reader"], "DSR-2026-0041")
    assert seen == "signed in, request DSR-2026-0041 listed"
    with pytest.raises(RuntimeError):
        dashboard_check(served["url"], served["reader"], "OTHER-TENANT-1")


def test_another_tenants_request_is_not_found(page: Any, served: dict[str, Any]) -> None:
    response = page.goto(f"/dashboard/requests/{served['other_request']}")
    assert response is not None and response.status == 404
    assert page.get_by_role("heading", level=1).inner_text() == "Not found"
    page.goto("/dashboard/requests?q=OTHER-TENANT-1")
    assert page.locator("table.requests").count() == 0 and "No request matches" in page.inner_text("main")


def _requests_due_soon(served: dict[str, Any]) -> None:
    """Four open requests of tenant "dash" due in 20, 7 and 3 days and overdue by 2, each with a job that a worker
    holds (a running job with a live lease, written straight into the served database: no worker will run it), so
    the Requests page shows every deadline state."""
    from datetime import timedelta

    from sqlalchemy import select

    from service.db import dispose_engines, session_scope
    from service.models import ApiKey, DeletionRequest, Job, JobStatus, ModelVersion, Tenant, utcnow
    from service.settings import Settings

    settings = Settings(env="development", data_dir=served["data_dir"])
    now = utcnow()
    try:
        with session_scope(settings) as s:
            tenant_id = s.execute(select(Tenant.id).where(Tenant.name == "dash")).scalar_one()
            key_id = s.execute(select(ApiKey.id).where(ApiKey.tenant_id == tenant_id)).scalars().first()
            version = s.execute(select(ModelVersion).where(ModelVersion.model_id == served["model_id"])
                                .order_by(ModelVersion.version.desc())).scalars().first()
            for n, days in enumerate((20, 7, 3, -2)):
                due = now + timedelta(days=days, hours=1 if days > 0 else -1)
                request = DeletionRequest(tenant_id=tenant_id, api_key_id=key_id, reason="consent withdrawn",
                                          method="rff", num_trajectories=1, model_id=served["model_id"],
                                          external_id=f"DSR-2026-003{n}", received_at=due - timedelta(days=30),
                                          created_at=now - timedelta(minutes=10 - n), due_at=due)
                s.add(request)
                s.flush()
                s.add(Job(tenant_id=tenant_id, kind="unlearn", deletion_request_id=request.id,
                          model_id=served["model_id"], base_version_id=version.id,
                          dataset_version_id=version.dataset_version_id, method="rff", config={},
                          status=JobStatus.RUNNING, phase="unlearning", progress=0.2 * (n + 1), eta_s=90.0 * (4 - n),
                          attempts=1, started_at=now, enqueued_at=now, lease_owner="screenshot",
                          lease_expires_at=now + timedelta(days=1)))
    finally:
        dispose_engines()


def test_screenshots_of_the_main_pages(browser: Any, page: Any, served: dict[str, Any],
                                       unlearning: dict[str, Any], tmp_path: Path) -> None:
    out = SCREENSHOTS if os.environ.get("RFF_UPDATE_SCREENSHOTS") == "1" else tmp_path
    out.mkdir(parents=True, exist_ok=True)
    _requests_due_soon(served)
    page.goto("/dashboard/requests")
    for state, text in (("ok", "days left"), ("amber", "days left — soon"), ("red", "days left — urgent"),
                        ("overdue", "OVERDUE by 2 days")):
        cell = page.locator(f".deadline-{state}").first
        assert text in cell.inner_text(), state  # each deadline state in words, beside its colour
    shots = {"requests": "/dashboard/requests", "request": f"/dashboard/requests/{unlearning['request_id']}",
             "certificate": f"/dashboard/requests/{unlearning['request_id']}/certificate",
             "trajectory": "/dashboard/trajectories?id=arm-3/run-1", "models": "/dashboard/models",
             "model": f"/dashboard/models/{served['model_id']}", "audit": "/dashboard/audit"}
    for name, path in shots.items():
        response = page.goto(path)
        assert response is not None and response.status == 200, (name, response and response.status)
        page.screenshot(path=str(out / f"{name}.png"), full_page=name in ("request", "certificate"))
    phone = browser.new_context(viewport={"width": 390, "height": 844}, base_url=served["url"],
                                storage_state=page.context.storage_state())
    try:
        tab = phone.new_page()
        tab.goto("/dashboard/requests")
        # nothing wider than the screen: the table turns into one block per request
        assert tab.evaluate("document.documentElement.scrollWidth") <= 390
        tab.screenshot(path=str(out / "requests-phone.png"), full_page=False)
    finally:
        phone.close()
    for name in [*shots, "requests-phone"]:
        assert (out / f"{name}.png").stat().st_size > 5_000, name
