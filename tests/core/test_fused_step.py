"""The fused Diffusion-QL step (:mod:`rff_core.agents.fused_step`) against the plain autograd formulation.

Both paths take the same random draws in the same order, so on the same agent state and batch their losses
and every parameter's gradient must agree: to ~1e-10 relative in float64 (where only the order of additions
differs), to float32 rounding in float32, and whole updates stay together over several steps.
"""

from __future__ import annotations

import copy

import pytest
import torch

from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig
from rff_core.data.sampler import TransitionBatch
from rff_core.unlearning.base import clone_agent

torch.set_num_threads(1)

STATE, ACTION, BATCH = 7, 3, 48


def _batch(dtype: torch.dtype, seed: int = 0, size: int = BATCH) -> TransitionBatch:
    gen = torch.Generator().manual_seed(seed)
    not_dones = (torch.rand(size, 1, generator=gen) > 0.2).to(dtype)
    return TransitionBatch(
        observations=torch.randn(size, STATE, generator=gen).to(dtype),
        actions=(torch.rand(size, ACTION, generator=gen) * 2 - 1).to(dtype),
        rewards=torch.randn(size, 1, generator=gen).to(dtype),
        next_observations=torch.randn(size, STATE, generator=gen).to(dtype),
        not_dones=not_dones,
    )


def _pair(dtype: torch.dtype, **overrides: object) -> tuple[DiffusionQL, DiffusionQL]:
    cfg = DiffusionQLConfig(state_dim=STATE, action_dim=ACTION, hidden_dim=32, normalize_observations=False,
                            **overrides)  # type: ignore[arg-type]
    agents = []
    for fused in (True, False):
        agent = DiffusionQL(cfg, seed=5, device="cpu", fused_update=fused)
        for module in agent.modules().values():
            module.to(dtype)
        agent.schedule = type(agent.schedule).create(cfg.beta_schedule, cfg.n_diffusion_steps, dtype=dtype)  # type: ignore[arg-type]
        agents.append(agent)
    return agents[0], agents[1]


def _grads(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    out = {}
    for name, p in module.named_parameters():
        assert p.grad is not None, f"{name} has no gradient"
        out[name] = p.grad.clone()
    return out


def _assert_close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], rtol: float) -> None:
    assert a.keys() == b.keys()
    for name in a:
        scale = float(b[name].abs().max()) + 1e-30
        err = float((a[name] - b[name]).abs().max())
        assert err <= rtol * scale, f"{name}: max error {err:.3g} vs scale {scale:.3g}"


def _losses_and_grads(fused: DiffusionQL, plain: DiffusionQL, batch: TransitionBatch, rtol: float) -> None:
    """Critic part, then actor part (through the same, not yet stepped critic), on the same draws."""
    from rff_core.agents.fused_step import FusedStep

    step = FusedStep(fused)
    with torch.no_grad():
        f_loss, f_q, f_target = step.critic_part(batch)
    p_loss, p_q, p_target = plain.critic_loss(batch)
    plain.critic_optimizer.zero_grad(set_to_none=True)
    p_loss.backward()
    torch.testing.assert_close(f_target, p_target, rtol=rtol, atol=rtol)
    torch.testing.assert_close(f_q, p_q.detach(), rtol=rtol, atol=rtol)
    assert float(f_loss) == pytest.approx(float(p_loss.detach()), rel=rtol)
    _assert_close(_grads(fused.critic), _grads(plain.critic), rtol)

    with torch.no_grad():
        f_actor, f_bc, f_ql = step.actor_part(batch)
    p_actor, p_bc, p_ql = plain.actor_loss(batch)
    params = list(plain.actor.parameters())
    plain.actor_optimizer.zero_grad(set_to_none=True)
    p_actor.backward(inputs=params)
    for f, p in ((f_actor, p_actor), (f_bc, p_bc), (f_ql, p_ql)):
        assert float(f) == pytest.approx(float(p.detach()), rel=rtol)
    _assert_close(_grads(fused.actor), _grads(plain.actor), rtol)
    assert torch.equal(fused.train_generator.get_state(), plain.train_generator.get_state())


@pytest.mark.parametrize("n_steps", [5, 2])
def test_losses_and_gradients_match_plain_in_float64(n_steps: int) -> None:
    fused, plain = _pair(torch.float64, n_diffusion_steps=n_steps, eta=2.5)
    _losses_and_grads(fused, plain, _batch(torch.float64), rtol=1e-9)


def test_losses_and_gradients_match_plain_in_float32() -> None:
    fused, plain = _pair(torch.float32)
    _losses_and_grads(fused, plain, _batch(torch.float32, seed=1), rtol=2e-4)


def test_max_q_backup_target_matches_plain() -> None:
    fused, plain = _pair(torch.float64, max_q_backup=True, max_q_backup_samples=3)
    _losses_and_grads(fused, plain, _batch(torch.float64, seed=2), rtol=1e-9)


def test_updates_follow_the_plain_updates() -> None:
    """Whole updates (clip, Adam, targets): the float64 trajectories of the two paths stay together."""
    fused, plain = _pair(torch.float64, ema_start_step=2, ema_every=1, grad_norm=0.5)
    for k in range(6):
        batch = _batch(torch.float64, seed=10 + k)
        mf, mp = fused.update(batch), plain.update(batch)
        for key, value in mp.to_dict().items():
            assert mf.to_dict()[key] == pytest.approx(value, rel=1e-7, abs=1e-10), key
    for name, module in fused.modules().items():
        other = dict(plain.modules()[name].named_parameters())
        for pname, p in module.named_parameters():
            torch.testing.assert_close(p, other[pname], rtol=1e-7, atol=1e-9)


def test_a_clone_trains_its_own_networks() -> None:
    """``clone_agent`` is a shallow copy: the clone must not reuse the original's fused step (its modules)."""
    agent, _ = _pair(torch.float32)
    agent.update(_batch(torch.float32))
    before = copy.deepcopy(agent.actor.state_dict())
    twin = clone_agent(agent, seed=1)
    twin.update(_batch(torch.float32, seed=3))
    assert all(torch.equal(v, agent.actor.state_dict()[k]) for k, v in before.items())
    assert not all(torch.equal(v, twin.actor.state_dict()[k]) for k, v in before.items())


@pytest.mark.parametrize("native_path", [True, False])
def test_mish_into_and_mish_bias_into_match_f_mish(native_path: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The buffer-writing activations of the fused step, through the C kernel and through torch ops."""
    import torch.nn.functional as F

    from rff_core.nn import mish_bias_into, mish_into, native

    if native_path:
        assert native.native_kernels_available(), "the C kernel should compile on this machine (gcc is present)"
    else:
        monkeypatch.setattr(native, "_library", lambda: None)
    gen = torch.Generator().manual_seed(0)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for shape, bias_shape in (((300, 257), (257,)), ((2, 150, 256), (2, 1, 256))):
            x = torch.randn(shape, generator=gen) * 6
            bias = torch.randn(bias_shape, generator=gen)
            want = (x + bias).requires_grad_()
            expected = F.mish(want)
            (grad,) = torch.autograd.grad(expected.sum(), want)
            y, d = torch.empty_like(x), torch.empty_like(x)
            mish_bias_into(x, bias, y, d)
            torch.testing.assert_close(y, expected.detach(), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(d, grad, rtol=1e-4, atol=1e-5)
            value_only = torch.empty_like(x)
            mish_bias_into(x, bias, value_only)
            torch.testing.assert_close(value_only, expected.detach(), rtol=1e-5, atol=1e-5)
            mish_into(x + bias, value_only, d)
            torch.testing.assert_close(value_only, expected.detach(), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(d, grad, rtol=1e-4, atol=1e-5)
    torch.set_num_threads(1)


def test_fused_step_without_native_kernels_matches_plain(monkeypatch: pytest.MonkeyPatch) -> None:
    """float32 on the pure-torch activation path (no C compiler): still the plain formulation's numbers."""
    from rff_core.nn import native

    monkeypatch.setattr(native, "_library", lambda: None)
    fused, plain = _pair(torch.float32)
    _losses_and_grads(fused, plain, _batch(torch.float32, seed=4), rtol=2e-4)
