"""The API process's collector tuning: applied while the app runs, undone at shutdown, off with 0."""

from __future__ import annotations

import gc

from test_api_support import TestClient

from service.api.app import create_app
from service.api.gc_tuning import tune_gc


def test_tune_gc_freezes_startup_objects_and_restores_everything() -> None:
    before = gc.get_threshold()
    frozen_before = gc.get_freeze_count()
    restore = tune_gc(12_345)
    try:
        assert gc.get_threshold() == (12_345, *before[1:])
        assert gc.get_freeze_count() > frozen_before  # what was alive is out of the collector's passes
    finally:
        restore()
    assert gc.get_threshold() == before
    assert gc.get_freeze_count() == 0


def test_zero_leaves_the_collector_alone() -> None:
    before = gc.get_threshold()
    restore = tune_gc(0)
    assert gc.get_threshold() == before and gc.get_freeze_count() == 0
    restore()
    assert gc.get_threshold() == before


def test_the_app_tunes_while_it_runs_and_undoes_it_at_shutdown(sqlite_settings) -> None:  # type: ignore[no-untyped-def]
    before = gc.get_threshold()
    settings = sqlite_settings.model_copy(update={"api_gc_gen0_threshold": 40_000})
    with TestClient(create_app(settings, enqueue=lambda s, j: None)) as client:
        assert client.get("/healthz").status_code == 200
        assert gc.get_threshold()[0] == 40_000 and gc.get_freeze_count() > 0
    assert gc.get_threshold() == before and gc.get_freeze_count() == 0
