"""rff_core.data.sampler and rff_core.data.normalizer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from rff_core.data import (
    DatasetError,
    Episode,
    ObservationNormalizer,
    TrajectoryDataset,
    TransitionBatch,
    TransitionSampler,
)


def make_dataset(seed=0):
    """Three episodes: ends in a terminal, ends in a timeout, ends in neither."""
    rng = np.random.default_rng(seed)
    eps = []
    for k, (length, end) in enumerate([(4, "terminal"), (5, "timeout"), (3, None)]):
        obs = rng.standard_normal((length + 1, 3)).astype(np.float32)
        term = np.zeros(length, bool)
        tout = np.zeros(length, bool)
        if end == "terminal":
            term[-1] = True
        elif end == "timeout":
            tout[-1] = True
        eps.append(
            Episode(
                obs[:-1],
                rng.standard_normal((length, 2)),
                rng.standard_normal(length),
                obs[1:],
                term,
                tout,
                id=f"e{k}",
            )
        )
    return TrajectoryDataset.from_episodes("s", "E-v0", eps)


@pytest.fixture
def ds():
    return make_dataset()


def gen(seed=0, device="cpu"):
    return torch.Generator(device=device).manual_seed(seed)


class TestSampler:
    def test_shapes_and_not_done_semantics(self, ds):
        s = TransitionSampler(ds, 5, gen())
        batches = list(s.iter_batches(shuffle=False))
        assert [len(b) for b in batches] == [5, 5, 2]
        b = TransitionBatch(
            *(
                torch.cat([getattr(x, f) for x in batches])
                for f in ("observations", "actions", "rewards", "next_observations", "not_dones")
            )
        )
        tr = ds.transitions()
        assert b.observations.shape == (12, 3) and b.actions.shape == (12, 2)
        assert b.rewards.shape == (12, 1) and b.not_dones.shape == (12, 1)
        assert b.observations.dtype == torch.float32 and b.not_dones.dtype == torch.float32
        assert torch.equal(b.observations, torch.from_numpy(np.array(tr.observations)))
        assert torch.equal(b.rewards[:, 0], torch.from_numpy(np.array(tr.rewards)))
        terminal_row = 3  # last step of e0
        timeout_row = 8  # last step of e1: a time limit, NOT a terminal
        assert tr.terminals[terminal_row] and tr.timeouts[timeout_row] and not tr.terminals[timeout_row]
        expected = np.ones(12, np.float32)
        expected[terminal_row] = 0.0
        assert b.not_dones[:, 0].tolist() == expected.tolist()
        assert b.not_dones[timeout_row, 0].item() == 1.0

    def test_sample_is_uniform_randint_with_generator(self, ds):
        s = TransitionSampler(ds, 7, gen(42))
        batch = s.sample()
        idx = torch.randint(0, 12, (7,), generator=gen(42))
        obs = torch.from_numpy(np.array(ds.transitions().observations))
        assert torch.equal(batch.observations, obs[idx])
        assert len(s.sample(batch_size=3)) == 3

    def test_deterministic_given_generator_state(self, ds):
        a = TransitionSampler(ds, 4, gen(7))
        b = TransitionSampler(ds, 4, gen(7))
        for _ in range(5):
            x, y = a.sample(), b.sample()
            assert torch.equal(x.observations, y.observations) and torch.equal(x.not_dones, y.not_dones)
        g = gen(3)
        c = TransitionSampler(ds, 4, g)
        state = g.get_state()
        first = [c.sample().actions for _ in range(3)] + [x.actions for x in c.iter_batches()]
        g.set_state(state)
        again = [c.sample().actions for _ in range(3)] + [x.actions for x in c.iter_batches()]
        assert all(torch.equal(p, q) for p, q in zip(first, again, strict=True))
        other = TransitionSampler(ds, 4, gen(8))
        assert not all(torch.equal(a.sample().actions, other.sample().actions) for _ in range(3))

    def test_epoch_covers_every_transition_once(self, ds):
        s = TransitionSampler(ds, 5, gen(1))
        seen = torch.cat([b.rewards[:, 0] for b in s.iterate_epoch()])
        assert sorted(seen.tolist()) == sorted(np.array(ds.transitions().rewards).tolist())
        assert seen.tolist() != np.array(ds.transitions().rewards).tolist()  # shuffled
        assert [len(b) for b in s.iter_batches(drop_last=True)] == [5, 5]
        assert s.batches_per_epoch() == 3 and s.batches_per_epoch(drop_last=True) == 2
        perm = torch.randperm(12, generator=gen(2))
        s2 = TransitionSampler(ds, 12, gen(2))
        (only,) = list(s2.iter_batches())
        assert torch.equal(only.rewards[:, 0], torch.from_numpy(np.array(ds.transitions().rewards))[perm])

    def test_inputs(self, ds):
        tr = ds.transitions()
        from_arrays = TransitionSampler(tr, 3, gen(0)).sample()
        from_dict = TransitionSampler(tr.as_dict(), 3, gen(0)).sample()
        from_ds = TransitionSampler(ds, 3, gen(0)).sample()
        assert torch.equal(from_arrays.observations, from_ds.observations)
        assert torch.equal(from_dict.observations, from_ds.observations)
        with pytest.raises(DatasetError, match="batch_size"):
            TransitionSampler(ds, 0, gen())
        with pytest.raises(DatasetError, match=r"torch\.Generator"):
            TransitionSampler(ds, 2, 0)
        with pytest.raises(DatasetError, match="TrajectoryDataset"):
            TransitionSampler([1, 2], 2, gen())
        empty = ds.forget_retain(ids=ds.ids).retain
        with pytest.raises(DatasetError, match="empty"):
            TransitionSampler(empty, 2, gen())

    def test_normalizer_applied_once(self, ds):
        norm = ObservationNormalizer.fit(ds)
        s = TransitionSampler(ds, 12, gen(0), normalizer=norm)
        (b,) = list(s.iter_batches(shuffle=False))
        tr = ds.transitions()
        assert torch.allclose(b.observations, torch.from_numpy(norm.normalize(tr.observations)))
        assert torch.allclose(b.next_observations, torch.from_numpy(norm.normalize(tr.next_observations)))
        assert s.normalizer is norm
        with pytest.raises(DatasetError, match="obs_dim"):
            TransitionSampler(ds, 2, gen(), normalizer=ObservationNormalizer.identity(5))

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda(self, ds):
        s = TransitionSampler(ds, 4, gen(5, "cuda"), device="cuda")
        b = s.sample()
        assert b.observations.is_cuda and b.not_dones.is_cuda
        idx = torch.randint(0, 12, (4,), generator=gen(5, "cuda"), device="cuda")
        obs = torch.from_numpy(np.array(ds.transitions().observations)).cuda()
        assert torch.equal(b.observations, obs[idx])
        assert sum(len(x) for x in s.iter_batches()) == 12
        with pytest.raises(DatasetError, match="generator lives on"):
            TransitionSampler(ds, 4, gen(5, "cpu"), device="cuda")
        with pytest.raises(DatasetError, match="generator lives on"):
            TransitionSampler(ds, 4, gen(5, "cuda"), device="cpu")


class TestNormalizer:
    def test_hand_computed(self):
        obs = np.array([[1.0, 2.0], [3.0, 6.0], [5.0, 10.0]], dtype=np.float32)
        # mean = [3, 6]; population std = [sqrt(8/3), sqrt(32/3)]
        norm = ObservationNormalizer.fit(obs, eps=1e-3)
        assert norm.mean.tolist() == [3.0, 6.0] and norm.mean.dtype == np.float32
        std = np.array([np.sqrt(8 / 3), np.sqrt(32 / 3)]) + 1e-3
        np.testing.assert_allclose(norm.std, std, rtol=1e-6)
        out = norm.normalize(np.array([5.0, 2.0]))
        np.testing.assert_allclose(out, [2.0 / std[0], -4.0 / std[1]], rtol=1e-6)
        assert out.dtype == np.float32
        np.testing.assert_allclose(norm.denormalize(out), [5.0, 2.0], rtol=1e-6)

    def test_fit_on_dataset_uses_observations_only(self, ds):
        norm = ObservationNormalizer.fit(ds, eps=0.0)
        obs = np.array(ds.transitions().observations, dtype=np.float64)
        np.testing.assert_allclose(norm.mean, obs.mean(0), rtol=1e-6)
        np.testing.assert_allclose(norm.std, obs.std(0), rtol=1e-6)
        default = ObservationNormalizer.fit(ds)
        np.testing.assert_allclose(default.std, obs.std(0) + 1e-3, rtol=1e-6)

    def test_torch_matches_numpy(self):
        norm = ObservationNormalizer(np.array([1.0, -2.0]), np.array([0.5, 4.0]))
        x = np.array([[2.0, 2.0], [0.0, -6.0]], dtype=np.float32)
        t = norm.normalize(torch.from_numpy(x))
        assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
        assert t.tolist() == [[2.0, 1.0], [-2.0, -1.0]]
        assert norm.normalize(x).tolist() == [[2.0, 1.0], [-2.0, -1.0]]
        assert torch.allclose(norm.denormalize(t), torch.from_numpy(x))
        t64 = norm.normalize(torch.from_numpy(x.astype(np.float64)))
        assert t64.dtype == torch.float64
        with pytest.raises(DatasetError, match="last dim"):
            norm.normalize(np.zeros((2, 3)))

    def test_dict_round_trip_is_exact(self, ds):
        norm = ObservationNormalizer.fit(ds)
        d = json.loads(json.dumps(norm.to_dict()))
        assert isinstance(d["mean"], list) and len(d["std"]) == 3
        back = ObservationNormalizer.from_dict(d)
        assert back == norm
        assert back.mean.tobytes() == norm.mean.tobytes() and back.std.tobytes() == norm.std.tobytes()
        with pytest.raises(DatasetError, match="not an observation normalizer"):
            ObservationNormalizer.from_dict({"kind": "other", "mean": [0], "std": [1]})

    def test_identity_and_validation(self):
        ident = ObservationNormalizer.identity(4)
        assert ident.is_identity and ident.obs_dim == 4
        x = np.arange(8, dtype=np.float32).reshape(2, 4)
        assert np.array_equal(ident.normalize(x), x)
        assert not ObservationNormalizer.fit(x).is_identity
        with pytest.raises(DatasetError, match="> 0"):
            ObservationNormalizer([0.0, 0.0], [1.0, 0.0])
        with pytest.raises(DatasetError, match="shape"):
            ObservationNormalizer([0.0, 0.0], [1.0])
        with pytest.raises(DatasetError, match="constant"):
            ObservationNormalizer.fit(np.ones((3, 2)), eps=0.0)
        with pytest.raises(DatasetError):
            ObservationNormalizer.fit(np.zeros((0, 2)))
        with pytest.raises(AttributeError):
            ident.mean = np.ones(4)  # frozen
        with pytest.raises(ValueError):
            ident.mean[0] = 1.0  # read-only array
