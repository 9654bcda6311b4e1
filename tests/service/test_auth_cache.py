"""The per-process authentication cache: entries expire, a revocation through the same process takes effect at
once, one through another process within ``auth_cache_s``, and ``auth_cache_s = 0`` checks every request."""

from __future__ import annotations

import asyncio
import threading
import time

from test_api_support import make_client, make_tenant

from service.api.auth_cache import AuthCache
from service.auth import Principal

P = Principal(key_id="k1", tenant_id="t1", scopes=frozenset({"requester"}))


def _fill(cache: AuthCache, raw_key: str, principal: Principal) -> None:
    """Look ``raw_key`` up through the cache, the lookup answering ``principal`` (what a request does)."""
    assert asyncio.run(cache.get_or_load(raw_key, _Lookup(principal, delay_s=0))) == principal


def test_entries_expire_and_can_be_forgotten() -> None:
    cache = AuthCache(0.2)
    _fill(cache, "rff_a_secret", P)
    assert cache.get("rff_a_secret") == P and cache.get("rff_b_other") is None
    cache.forget_key("k1")
    assert cache.get("rff_a_secret") is None
    _fill(cache, "rff_a_secret", P)
    time.sleep(0.25)
    assert cache.get("rff_a_secret") is None


def test_a_zero_ttl_caches_nothing_and_the_size_is_bounded() -> None:
    off = AuthCache(0)
    _fill(off, "rff_a_secret", P)
    assert off.get("rff_a_secret") is None
    small = AuthCache(60, max_entries=2)
    for i in range(3):
        _fill(small, f"key-{i}", Principal(key_id=f"k{i}", tenant_id="t", scopes=frozenset()))
    assert small.get("key-0") is None and small.get("key-2") is not None  # the oldest went first


class _Lookup:
    """A key lookup that takes ``delay_s``, counting its calls; ``answers`` pops one result (or exception) per call."""

    def __init__(self, *answers: Principal | Exception | None, delay_s: float = 0.05) -> None:
        self.answers = list(answers)
        self.calls = 0
        self.delay_s = delay_s

    async def __call__(self) -> Principal | None:
        self.calls += 1
        answer = self.answers.pop(0)
        await asyncio.sleep(self.delay_s)
        if isinstance(answer, Exception):
            raise answer
        return answer


def test_callers_that_miss_together_share_one_lookup() -> None:
    async def scenario() -> None:
        cache, lookup = AuthCache(60), _Lookup(P)
        got = await asyncio.gather(*(cache.get_or_load("rff_a_secret", lookup) for _ in range(12)))
        assert got == [P] * 12 and lookup.calls == 1
        assert cache.get("rff_a_secret") == P  # and the result is cached
        assert await cache.get_or_load("rff_a_secret", lookup) == P and lookup.calls == 1

    asyncio.run(scenario())


def test_a_bad_key_or_a_failed_lookup_is_shared_but_not_kept() -> None:
    async def scenario() -> None:
        cache, lookup = AuthCache(60), _Lookup(None, RuntimeError("database away"), P)
        assert await asyncio.gather(*(cache.get_or_load("k", lookup) for _ in range(3))) == [None] * 3
        failed = await asyncio.gather(*(cache.get_or_load("k", lookup) for _ in range(3)), return_exceptions=True)
        assert [str(e) for e in failed] == ["database away"] * 3
        assert lookup.calls == 2 and cache.get("k") is None
        assert await cache.get_or_load("k", lookup) == P and lookup.calls == 3

    asyncio.run(scenario())


def test_a_lookup_begun_before_a_revocation_is_not_cached_nor_joined_after_it() -> None:
    async def scenario() -> None:
        cache, lookup = AuthCache(60), _Lookup(P, None, delay_s=0.1)
        before = asyncio.ensure_future(cache.get_or_load("rff_a_secret", lookup))
        await asyncio.sleep(0.02)
        cache.forget_key("k1")  # revoked while the first lookup runs
        after = await cache.get_or_load("rff_a_secret", lookup)
        assert after is None and lookup.calls == 2  # its own lookup, which sees the revocation
        assert await before == P  # the caller that came before the revocation gets what it looked up
        assert cache.get("rff_a_secret") is None

    asyncio.run(scenario())


def test_a_caller_giving_up_does_not_cancel_the_others_lookup() -> None:
    async def scenario() -> None:
        cache, lookup = AuthCache(60), _Lookup(P, delay_s=0.1)
        first = asyncio.ensure_future(cache.get_or_load("k", lookup))
        await asyncio.sleep(0.01)
        second = asyncio.ensure_future(cache.get_or_load("k", lookup))
        await asyncio.sleep(0.01)
        first.cancel()
        assert await second == P and lookup.calls == 1 and first.cancelled()

    asyncio.run(scenario())


def test_callers_on_different_event_loops_each_get_an_answer() -> None:
    # A test client runs each request in an event loop of its own: a lookup is shared only within its loop.
    cache, results, errors = AuthCache(60), [], []
    started = threading.Barrier(2)

    async def one() -> None:
        started.wait()
        results.append(await cache.get_or_load("k", _Lookup(P, delay_s=0.1)))

    def in_own_loop() -> None:
        try:
            asyncio.run(one())
        except Exception as exc:  # what a loop-bound shared lookup raised ("attached to a different loop")
            errors.append(exc)

    threads = [threading.Thread(target=in_own_loop) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and results == [P, P]


def test_without_a_ttl_every_caller_looks_up() -> None:
    async def scenario() -> None:
        cache, lookup = AuthCache(0), _Lookup(P, P, P)
        assert await asyncio.gather(*(cache.get_or_load("k", lookup) for _ in range(3))) == [P] * 3
        assert lookup.calls == 3

    asyncio.run(scenario())


def _revoke_elsewhere(settings, ttl: float):  # type: ignore[no-untyped-def]
    """A key used through app B (another API process), then revoked through app A."""
    settings = settings.model_copy(update={"auth_cache_s": ttl})
    a, _ = make_client(settings)
    b, _ = make_client(settings)
    tenant = make_tenant(settings)
    key = a.post("/v1/api-keys", headers=tenant.headers(), json={"name": "n", "scopes": ["requester"]}).json()
    h = {"Authorization": f"Bearer {key['key']}"}
    assert a.get("/v1/jobs", headers=h).status_code == 200 and b.get("/v1/jobs", headers=h).status_code == 200
    assert a.delete(f"/v1/api-keys/{key['id']}", headers=tenant.headers()).status_code == 200
    return a, b, h


def test_revocation_in_another_process_takes_effect_within_the_ttl(pg_settings) -> None:  # type: ignore[no-untyped-def]
    a, b, h = _revoke_elsewhere(pg_settings, 1.0)
    assert a.get("/v1/jobs", headers=h).status_code == 401  # the revoking process forgot it at once
    assert b.get("/v1/jobs", headers=h).status_code == 200  # the other still trusts it, for at most 1 s
    time.sleep(1.1)
    assert b.get("/v1/jobs", headers=h).status_code == 401


def test_without_the_cache_revocation_is_immediate_everywhere(pg_settings) -> None:  # type: ignore[no-untyped-def]
    _, b, h = _revoke_elsewhere(pg_settings, 0)
    assert b.get("/v1/jobs", headers=h).status_code == 401
