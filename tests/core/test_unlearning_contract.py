"""The contract every registered unlearning method must honour, run over ``available_methods()``.

Each method runs on one tiny trained agent with a tiny budget (``TINY``; a method without an entry runs with
its defaults, which must then be cheap on a 16-unit network). A method joins automatically when it registers.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.agents.training import build_agent
from rff_core.data import Episode, TrajectoryDataset, TransitionArrays, UnknownTrajectoryError
from rff_core.data.sampler import TransitionSampler
from rff_core.unlearning import UnlearningResult, available_methods, build_config, get_method, unlearn

torch.set_num_threads(1)

METHODS = available_methods()

TINY: dict[str, dict[str, Any]] = {
    "retrain": {"steps": 4},
    "finetune": {"steps": 4},
    "random_reward": {"steps": 4},
    "trajdeleter": {"stage1_steps": 4, "block_steps": 1, "stage2_steps": 2},
    "erasediff": {"steps": 4},
    "rff": {"steps": 4, "fisher_batches": 2},
}

LENGTHS = (18, 23, 15, 20, 17, 25, 19, 21)  # distinct, so transition counts identify the episodes


def _dataset() -> TrajectoryDataset:
    rng = np.random.default_rng(7)
    episodes = []
    for k, length in enumerate(LENGTHS):
        obs = rng.normal(size=(length + 1, 4)).astype(np.float32)
        act = np.tanh(obs[:-1, :2] + 0.5 * (k % 2)).astype(np.float32)
        terminals = np.zeros(length, dtype=bool)
        terminals[-1] = k % 3 == 0
        episodes.append(Episode(
            observations=obs[:-1], actions=act, rewards=(obs[:-1, 0] - act[:, 1]).astype(np.float32),
            next_observations=obs[1:], terminals=terminals,
            timeouts=~terminals & (np.arange(length) == length - 1),
            id=f"traj-{k}", task=k % 2, tags=("even",) if k % 2 == 0 else ("odd",),
        ))
    return TrajectoryDataset.from_episodes("contract", "HalfCheetah-v5", episodes)


def _state(agent: DiffusionQL) -> dict[str, torch.Tensor]:
    out = {f"{name}.{k}": v.detach().clone() for name, m in agent.modules().items() for k, v in m.state_dict().items()}
    out["train_generator"] = agent.train_generator.get_state()
    out["act_generator"] = agent.act_generator.get_state()
    return out


def _weights(agent: DiffusionQL) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v for name, m in agent.modules().items() for k, v in m.state_dict().items()}


def _identical(a: DiffusionQL, b: DiffusionQL) -> bool:
    wa, wb = _weights(a), _weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.fixture(scope="module")
def dataset() -> TrajectoryDataset:
    return _dataset()


@pytest.fixture(scope="module")
def trained(dataset: TrajectoryDataset) -> Iterator[tuple[DiffusionQL, dict[str, torch.Tensor]]]:
    agent = build_agent(dataset, seed=1, device="cpu", hidden_dim=16, batch_size=16, ema_start_step=0,
                        ema_every=1)
    sampler = TransitionSampler(dataset, 16, torch.Generator().manual_seed(5))
    for _ in range(8):
        agent.update(sampler.sample())
    yield agent, _state(agent)


FORGET = ("traj-5", "traj-2")  # request order differs from dataset order on purpose
_cache: dict[tuple[str, int], tuple[DiffusionQL, UnlearningResult]] = {}


def _run(method: str, agent: DiffusionQL, dataset: TrajectoryDataset, seed: int = 0, **kw: Any
         ) -> tuple[DiffusionQL, UnlearningResult]:
    return unlearn(agent, dataset, method=method, config=TINY.get(method), seed=seed,
                   **({"forget_ids": FORGET} | kw))


def _cached(method: str, agent: DiffusionQL, dataset: TrajectoryDataset, seed: int = 0
            ) -> tuple[DiffusionQL, UnlearningResult]:
    if (method, seed) not in _cache:
        _cache[(method, seed)] = _run(method, agent, dataset, seed)
    return _cache[(method, seed)]


@pytest.mark.parametrize("method", METHODS)
def test_result_is_a_valid_record(method: str, trained, dataset: TrajectoryDataset) -> None:
    agent, _ = trained
    new, result = _cached(method, agent, dataset)
    assert isinstance(new, DiffusionQL) and new is not agent
    decoded = json.loads(json.dumps(result.to_dict()))
    assert decoded["method"] == method == result.method
    config = build_config(get_method(method), TINY.get(method))
    assert result.gradient_steps == config.total_gradient_steps() > 0
    assert result.config == decoded["config"]
    # the loss history: steps strictly increasing, the last one the total; every metric a finite number
    steps = [row["step"] for row in result.losses]
    assert steps and steps[-1] == result.gradient_steps and all(b >= a for a, b in itertools.pairwise(steps))
    assert all(1 <= h["step"] <= result.gradient_steps for h in result.losses)
    for row in result.losses:
        assert isinstance(row["phase"], str)
        assert all(np.isfinite(v) for k, v in row.items() if k != "phase"), row
    assert result.forget_ids == ("traj-2", "traj-5")  # dataset order
    assert result.request == {"ids": list(FORGET), "where": None}
    assert result.num_forget_transitions == LENGTHS[2] + LENGTHS[5]
    assert result.num_retain_transitions == sum(LENGTHS) - LENGTHS[2] - LENGTHS[5]
    assert result.wall_time_s > 0 and all(v >= 0 for v in result.phase_seconds.values())
    assert all(torch.isfinite(v).all() for v in _weights(new).values())


@pytest.mark.parametrize("method", METHODS)
def test_same_seed_is_bit_identical_and_another_seed_differs(method: str, trained, dataset) -> None:
    agent, _ = trained
    first, r1 = _cached(method, agent, dataset, seed=0)
    again, r2 = _run(method, agent, dataset, seed=0)
    assert _identical(first, again)
    assert r1.losses == r2.losses
    other, _ = _cached(method, agent, dataset, seed=1)
    wa, wb = _weights(first), _weights(other)
    assert any(not torch.equal(wa[k], wb[k]) for k in wa if k.startswith("actor."))


@pytest.mark.parametrize("method", METHODS)
def test_original_agent_is_untouched(method: str, trained, dataset) -> None:
    agent, before = trained
    step = agent.step
    _cached(method, agent, dataset)
    after = _state(agent)
    assert after.keys() == before.keys()
    assert all(torch.equal(after[k], before[k]) for k in before)
    assert agent.step == step


@pytest.mark.parametrize("method", METHODS)
def test_unknown_ids_are_named(method: str, trained, dataset) -> None:
    agent, _ = trained
    with pytest.raises(UnknownTrajectoryError, match="nope-1") as info:
        unlearn(agent, dataset, forget_ids=["traj-1", "nope-1", "nope-2"], method=method, config=TINY.get(method))
    assert set(info.value.ids) == {"nope-1", "nope-2"}


@pytest.mark.parametrize("method", METHODS)
def test_where_selector_forgets_a_task(method: str, trained, dataset) -> None:
    agent, _ = trained
    _, result = _run(method, agent, dataset, forget_ids=None, where={"task": 1})
    odd = tuple(f"traj-{k}" for k in range(1, len(LENGTHS), 2))
    assert result.forget_ids == odd
    assert result.request == {"ids": None, "where": {"task": 1}}
    assert result.num_forget_transitions == sum(LENGTHS[1::2])
    assert result.num_retain_transitions == sum(LENGTHS[0::2])


def _with_forget_rows(dataset: TrajectoryDataset, ids: tuple[str, ...], change) -> TrajectoryDataset:
    """``dataset`` with ``change(array)`` applied to the rows of ``ids`` in obs / actions / rewards / next obs.

    Built with ``check_values=False`` so NaN may be planted (content hashes stay those of the clean data).
    """
    rows = dataset.transition_indices(ids)
    arrays = [np.array(a, copy=True) for a in dataset.transitions().as_tuple()]
    for f in range(4):
        arrays[f][rows] = change(arrays[f][rows])
    return TrajectoryDataset(dataset.name, dataset.env_id, TransitionArrays(*arrays), dataset.boundaries,
                             dataset.infos, dataset.metadata, check_values=False)


@pytest.mark.parametrize("method", [m for m in METHODS if not get_method(m).uses_forget_data])
def test_methods_that_must_not_read_forget_data_never_do(method: str, trained, dataset) -> None:
    agent, _ = trained
    poisoned = _with_forget_rows(dataset, ("traj-2", "traj-5"), lambda a: np.full_like(a, np.nan))
    new, result = _run(method, agent, poisoned)
    assert all(torch.isfinite(v).all() for v in _weights(new).values())
    assert all(np.isfinite(v) for row in result.losses for k, v in row.items() if k != "phase")
    # not just finite: exactly what the clean data gives, so no value of D_f had any influence
    clean, _ = _cached(method, agent, dataset)
    assert _identical(new, clean)


@pytest.mark.parametrize("method", [m for m in METHODS if get_method(m).uses_forget_data])
def test_methods_that_declare_forget_data_use_it(method: str, trained, dataset) -> None:
    agent, _ = trained
    shifted = _with_forget_rows(dataset, ("traj-2", "traj-5"), lambda a: a + 0.5)
    new, _ = _run(method, agent, shifted)
    clean, _ = _cached(method, agent, dataset)
    assert not _identical(new, clean)
