"""BatchRunner: items that wait go together, each caller gets its own outcome, a failing batch fails only its
items, and stopping handles what is queued."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Sequence

import pytest

from service.batching import BatchRunner


def test_items_waiting_while_a_batch_runs_go_together_in_order() -> None:
    release = threading.Event()
    seen: list[list[int]] = []

    def handle(items: Sequence[int]) -> list[int]:
        seen.append(list(items))
        if items[0] == 0:
            release.wait(10)  # hold the first batch so the others queue up behind it
        return [i * 10 for i in items]

    runner: BatchRunner[int, int] = BatchRunner(handle, max_batch=4, name="t")
    first = runner.submit(0)
    while not seen:
        pass
    futures = [runner.submit(i) for i in range(1, 7)]
    release.set()
    assert first.result(10) == 0
    assert [f.result(10) for f in futures] == [10, 20, 30, 40, 50, 60]
    runner.stop()
    assert seen == [[0], [1, 2, 3, 4], [5, 6]]  # at most max_batch each, in submission order
    assert (runner.batches, runner.items) == (3, 7)


def test_each_caller_gets_its_own_outcome_and_a_crash_fails_only_its_batch() -> None:
    def handle(items: Sequence[int]) -> list[int | BaseException]:
        if -1 in items:
            raise RuntimeError("the handler crashed")
        return [ValueError(f"bad {i}") if i % 2 else i for i in items]

    runner: BatchRunner[int, int] = BatchRunner(handle, max_batch=1, name="t")
    ok, bad, crash, after = (runner.submit(i) for i in (2, 3, -1, 4))
    assert ok.result(10) == 2
    with pytest.raises(ValueError, match="bad 3"):
        bad.result(10)
    with pytest.raises(RuntimeError, match="crashed"):
        crash.result(10)
    assert after.result(10) == 4  # the runner goes on after a crashed batch
    runner.stop()


def test_a_wrong_number_of_outcomes_fails_the_batch() -> None:
    runner: BatchRunner[int, int] = BatchRunner(lambda items: [], max_batch=8, name="t")
    with pytest.raises(RuntimeError, match="0 outcomes for 1 items"):
        runner.submit(1).result(10)
    runner.stop()


def test_stop_handles_what_is_queued_then_refuses_new_items() -> None:
    gate = threading.Event()

    def handle(items: Sequence[int]) -> list[int]:
        gate.wait(10)
        return list(items)

    runner: BatchRunner[int, int] = BatchRunner(handle, max_batch=2, threads=2, name="t")
    futures = [runner.submit(i) for i in range(5)]
    gate.set()
    runner.stop()
    assert [f.result(0) for f in futures] == [0, 1, 2, 3, 4]
    with pytest.raises(RuntimeError, match="stopped"):
        runner.submit(9)


def test_bad_sizes_are_refused() -> None:
    with pytest.raises(ValueError):
        BatchRunner(lambda items: items, max_batch=0)


def test_coroutines_get_their_own_outcomes_with_one_wake_up_per_batch() -> None:
    release = threading.Event()

    def handle(items: Sequence[int]) -> list[int | BaseException]:
        if items[0] == 0:
            release.wait(10)
        return [ValueError(f"bad {i}") if i % 3 == 2 else i * 10 for i in items]

    runner: BatchRunner[int, int] = BatchRunner(handle, max_batch=16, name="t")

    async def main() -> tuple[list[object], int]:
        loop = asyncio.get_running_loop()
        wake_ups = 0
        original = loop.call_soon_threadsafe

        def counting(*args, **kwargs):  # type: ignore[no-untyped-def]
            nonlocal wake_ups
            wake_ups += 1
            return original(*args, **kwargs)

        loop.call_soon_threadsafe = counting  # type: ignore[method-assign]
        first = asyncio.ensure_future(runner.run(0))
        await asyncio.sleep(0.05)  # the first batch (item 0) is taken and held
        rest = [asyncio.ensure_future(runner.run(i)) for i in range(1, 9)]
        await asyncio.sleep(0.05)  # all eight are queued behind the held first batch
        release.set()
        outcomes = await asyncio.gather(first, *rest, return_exceptions=True)
        return outcomes, wake_ups

    outcomes, wake_ups = asyncio.run(main())
    runner.stop()
    assert [o if isinstance(o, int) else str(o) for o in outcomes] == [
        0, 10, "bad 2", 30, 40, "bad 5", 60, 70, "bad 8"]
    assert runner.batches == 2
    assert wake_ups == 2  # one per batch, not one per item


def test_a_cancelled_coroutine_does_not_disturb_the_others() -> None:
    gate = threading.Event()

    def handle(items: Sequence[int]) -> list[int]:
        gate.wait(10)
        return list(items)

    runner: BatchRunner[int, int] = BatchRunner(handle, max_batch=8, name="t")

    async def main() -> list[int]:
        tasks = [asyncio.ensure_future(runner.run(i)) for i in range(3)]
        await asyncio.sleep(0.05)
        tasks[1].cancel()
        gate.set()
        kept = await asyncio.gather(tasks[0], tasks[2])
        assert tasks[1].cancelled()
        return list(kept)

    assert asyncio.run(main()) == [0, 2]
    runner.stop()


def test_a_busy_runner_lingers_for_companions_an_idle_one_does_not() -> None:
    seen: list[list[str]] = []
    gate = threading.Event()

    def handle(items: Sequence[str]) -> list[str]:
        seen.append(list(items))
        if items[0] == "hold":
            gate.wait(10)
        return list(items)

    runner: BatchRunner[str, str] = BatchRunner(handle, max_batch=8, linger_s=1.0, name="t")
    # idle (no batch of several yet): an item runs at once; one arriving 0.2 s later is a batch of its own
    alone = runner.submit("a1")
    threading.Event().wait(0.2)
    late = runner.submit("a2")
    assert (alone.result(10), late.result(10)) == ("a1", "a2")
    assert seen == [["a1"], ["a2"]]

    # make it busy: a held batch with two items queued behind it, which then go together
    held = runner.submit("hold")
    while len(seen) < 3:
        pass
    pair = [runner.submit("b1"), runner.submit("b2")]
    gate.set()
    held.result(10)
    [f.result(10) for f in pair]
    assert seen[-1] == ["b1", "b2"]

    # busy: the next batch's first item waits for one arriving 0.2 s later (within the 1 s linger)
    first = runner.submit("c1")
    threading.Event().wait(0.2)
    second = runner.submit("c2")
    assert (first.result(10), second.result(10)) == ("c1", "c2")
    assert seen[-1] == ["c1", "c2"]
    runner.stop()


def test_a_negative_linger_is_refused() -> None:
    with pytest.raises(ValueError, match="linger_s"):
        BatchRunner(lambda items: items, max_batch=1, linger_s=-1)


def test_after_batch_runs_once_the_callers_have_their_outcomes_and_its_failure_is_only_logged(caplog) -> None:  # type: ignore[no-untyped-def]
    after_started = threading.Event()
    release_after = threading.Event()
    seen: list[tuple[list[int], list[object]]] = []

    def after(items: Sequence[int], outcomes: Sequence[int | BaseException]) -> None:
        seen.append((list(items), list(outcomes)))
        after_started.set()
        release_after.wait(10)
        if 99 in items:
            raise RuntimeError("broker down")

    runner: BatchRunner[int, int] = BatchRunner(lambda items: [i * 10 for i in items], max_batch=4, name="t",
                                                after_batch=after)
    first = runner.submit(1)
    assert first.result(10) == 10  # answered while after_batch still holds the thread
    assert after_started.wait(10) and seen == [([1], [10])]
    assert not runner.wait_idle(0.1)  # not idle until after_batch is done
    release_after.set()
    assert runner.wait_idle(10)
    failing = runner.submit(99)
    assert failing.result(10) == 990 and runner.wait_idle(10)  # its after_batch failed: the caller never knows
    assert "after_batch failed" in caplog.text
    assert runner.submit(2).result(10) == 20  # and the runner goes on
    runner.stop()
    assert [s[0] for s in seen] == [[1], [99], [2]]
