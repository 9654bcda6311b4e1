"""Schedules, the noise network, the forward process and both sampling paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rff_core.diffusion import (
    DiffusionSchedule,
    NoiseMLP,
    denoise_from,
    denoising_loss,
    make_betas,
    noise_actions,
    sample_differentiable,
    sample_no_grad,
    sinusoidal_embedding,
)
from rff_core.nn import mish

torch.set_num_threads(1)


def test_vp_schedule_matches_reference_golden_values() -> None:
    # Values published for Diffusion-QL's vp schedule with N = 5 (anchors §1.2).
    s = DiffusionSchedule.create("vp", 5, dtype=torch.float64)
    np.testing.assert_allclose(s.betas.numpy(), [0.1959, 0.4588, 0.6358, 0.7549, 0.8350], atol=5e-5)
    np.testing.assert_allclose(s.alphas_cumprod.numpy(), [0.8041, 0.4352, 0.1585, 0.0389, 0.0064], atol=5e-5)
    np.testing.assert_allclose(
        s.sqrt_one_minus_alphas_cumprod.numpy(), [0.443, 0.752, 0.917, 0.980, 0.997], atol=5e-4
    )


def test_vp_first_beta_closed_form() -> None:
    # β₁ = 1 − exp(−0.1/5 − 0.5·9.9·1/25)
    assert make_betas("vp", 5)[0] == pytest.approx(1 - math.exp(-0.02 - 0.198), rel=1e-12)


def test_linear_and_cosine_schedules() -> None:
    np.testing.assert_allclose(make_betas("linear", 3), [1e-4, 0.01005, 0.02])
    cos = make_betas("cosine", 1000)
    assert cos.max() <= 0.999 and cos.min() > 0
    with pytest.raises(ValueError, match="unknown beta schedule"):
        make_betas("quadratic", 5)  # type: ignore[arg-type]


def test_posterior_coefficients_reconstruct_mean() -> None:
    # For t > 0 the posterior mean of x_{t-1} given x_t and x_0 must satisfy c1·√ᾱ_t... check via identity:
    # with x_t = √ᾱ_t·x0 (no noise), the posterior mean is √ᾱ_{t-1}·x0.
    s = DiffusionSchedule.create("vp", 5, dtype=torch.float64)
    ac = s.alphas_cumprod
    for t in range(1, 5):
        mean = s.posterior_mean_coef1[t] + s.posterior_mean_coef2[t] * torch.sqrt(ac[t])
        assert float(mean) == pytest.approx(math.sqrt(float(ac[t - 1])), rel=1e-9)


def test_sinusoidal_embedding_hand_values() -> None:
    emb = sinusoidal_embedding(torch.tensor([0, 1, 3]), 16)
    assert emb.shape == (3, 16)
    np.testing.assert_allclose(emb[0, :8].numpy(), 0.0, atol=1e-7)
    np.testing.assert_allclose(emb[0, 8:].numpy(), 1.0, atol=1e-7)
    freq1 = math.exp(-math.log(10000.0) / 7)
    assert float(emb[1, 0]) == pytest.approx(math.sin(1.0), abs=1e-6)
    assert float(emb[2, 1]) == pytest.approx(math.sin(3 * freq1), abs=1e-6)
    assert float(emb[2, 9]) == pytest.approx(math.cos(3 * freq1), abs=1e-6)
    assert float(emb[1, 7]) == pytest.approx(math.sin(1e-4), abs=1e-7)


def test_fused_mish_matches_native_value_and_gradient() -> None:
    x = torch.linspace(-25, 25, 4001, dtype=torch.float64).requires_grad_()
    y = mish(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    x2 = x.detach().clone().requires_grad_()
    y2 = F.mish(x2)
    (g2,) = torch.autograd.grad(y2.sum(), x2)
    torch.testing.assert_close(y.detach(), y2.detach(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(g, g2, rtol=1e-9, atol=1e-10)
    with torch.no_grad():
        torch.testing.assert_close(mish(x2), F.mish(x2), rtol=1e-12, atol=1e-12)


def _reference_forward(model: NoiseMLP, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """The reference's literal concatenation form, built from the same parameters."""
    emb = sinusoidal_embedding(t, 16)
    temb = model.time_out(F.mish(model.time_in(emb)))
    h = torch.cat([x, temb, s], dim=-1)
    h = F.mish(F.linear(h, model.first_layer_weight(), model.in_bias))
    h = F.mish(model.layer2(h))
    h = F.mish(model.layer3(h))
    return model.final(h)


def test_split_first_layer_equals_concatenated_input() -> None:
    torch.manual_seed(0)
    model = NoiseMLP(state_dim=7, action_dim=3, n_steps=5)
    x, s = torch.randn(64, 3), torch.randn(64, 7)
    t = torch.randint(0, 5, (64,))
    torch.testing.assert_close(model(x, t, s), _reference_forward(model, x, t, s), rtol=1e-5, atol=1e-5)
    shared = model(x, 2, s)
    torch.testing.assert_close(shared, _reference_forward(model, x, torch.full((64,), 2), s), rtol=1e-5, atol=1e-5)


def test_noise_actions_formula() -> None:
    s = DiffusionSchedule.create("vp", 5)
    a, eps = torch.ones(2, 2), torch.full((2, 2), 2.0)
    out = noise_actions(s, a, torch.tensor([0, 4]), eps)
    expect0 = math.sqrt(0.80413) * 1 + math.sqrt(1 - 0.80413) * 2
    assert float(out[0, 0]) == pytest.approx(expect0, abs=2e-3)
    assert float(out[1, 1]) == pytest.approx(float(s.sqrt_alphas_cumprod[4] + 2 * s.sqrt_one_minus_alphas_cumprod[4]))


def _model_and_states() -> tuple[NoiseMLP, DiffusionSchedule, torch.Tensor]:
    torch.manual_seed(1)
    return NoiseMLP(5, 2, 5, hidden_dim=32), DiffusionSchedule.create("vp", 5), torch.randn(16, 5)


def test_differentiable_path_reaches_every_parameter() -> None:
    model, sched, states = _model_and_states()
    actions = sample_differentiable(model, sched, states, 1.0, torch.Generator().manual_seed(0))
    assert actions.requires_grad
    # Large weights on the output so the final clamp does not zero all gradients.
    actions.sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_acting_path_builds_no_graph() -> None:
    model, sched, states = _model_and_states()
    actions = sample_no_grad(model, sched, states, 1.0, torch.Generator().manual_seed(0))
    assert not actions.requires_grad and actions.grad_fn is None
    with pytest.raises(RuntimeError):
        actions.sum().backward()


def test_both_paths_draw_the_same_sample_and_respect_max_action() -> None:
    model, sched, states = _model_and_states()
    a = sample_differentiable(model, sched, states, 0.5, torch.Generator().manual_seed(3))
    b = sample_no_grad(model, sched, states, 0.5, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a.detach(), b)
    assert float(b.abs().max()) <= 0.5


def test_denoise_from_single_step_is_clamped_x0_prediction_and_mixed_steps_match() -> None:
    model, sched, states = _model_and_states()
    x = torch.randn(16, 2)
    # From step 0 the result is the posterior mean at t = 0, i.e. coef1·x̂0 + coef2·x (no noise).
    out0 = denoise_from(model, sched, x, torch.zeros(16, dtype=torch.long), states, 1.0, None)
    eps = model(x, 0, states)
    x0 = (sched.sqrt_recip_alphas_cumprod[0] * x - sched.sqrt_recipm1_alphas_cumprod[0] * eps).clamp(-1, 1)
    expect = (sched.posterior_mean_coef1[0] * x0 + sched.posterior_mean_coef2[0] * x).clamp(-1, 1)
    torch.testing.assert_close(out0, expect)
    # A batch mixing start steps gives, for rows starting at 0, the same as a batch of only those rows.
    steps = torch.tensor([0, 3] * 8)
    mixed = denoise_from(model, sched, x, steps, states, 1.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(mixed[steps == 0], out0[steps == 0])
    mixed.sum().backward()
    assert all(p.grad is not None for p in model.parameters())


def test_denoising_loss_decreases_with_training_on_fixed_data() -> None:
    model, sched, states = _model_and_states()
    actions = torch.tanh(states[:, :2])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    first = denoising_loss(model, sched, actions, states, torch.Generator().manual_seed(9)).item()
    for _ in range(150):
        opt.zero_grad()
        denoising_loss(model, sched, actions, states, gen).backward()
        opt.step()
    last = denoising_loss(model, sched, actions, states, torch.Generator().manual_seed(9)).item()
    assert last < 0.7 * first


def test_native_and_torch_mish_paths_agree_with_f_mish() -> None:
    from rff_core.nn import native

    x = (torch.randn(300, 257) * 6).requires_grad_()
    assert native.native_kernels_available(), "the C kernel should compile on this machine (gcc is present)"
    y, d = native.mish_forward_derivative(x.detach())  # type: ignore[misc]
    expected = F.mish(x)
    (grad,) = torch.autograd.grad(expected.sum(), x)
    torch.testing.assert_close(y, expected.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(d, grad, rtol=1e-4, atol=1e-5)
    # A transposed (non-contiguous) input takes the pure-torch path; it must agree as well.
    xt = x.detach().t().requires_grad_()
    assert native.mish_forward(xt) is None
    yt = mish(xt)
    (gt,) = torch.autograd.grad(yt.sum(), xt)
    torch.testing.assert_close(yt.detach(), expected.detach().t(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(gt, grad.t(), rtol=1e-4, atol=1e-5)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        torch.testing.assert_close(native.mish_forward(x.detach()), expected.detach(), rtol=1e-5, atol=1e-5)
    torch.set_num_threads(1)


def test_loading_the_native_kernel_keeps_subnormal_floats(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The kernel is compiled with -ffast-math but linked without it: crtfastmath's constructor would turn on
    flush-to-zero for the whole process on load, making every float below 2⁻¹²⁶ zero in numpy, torch and Python."""
    import subprocess
    import sys

    probe = ("import sys, numpy as np, torch; from rff_core.nn import native; "
             "assert native.native_kernels_available(); "
             "print(sys.float_info.min / 2 > 0, float(np.float32(1e-39)) > 0, float(torch.tensor(1e-39)) > 0)")
    env = {**__import__("os").environ, "RFF_KERNEL_CACHE": str(tmp_path / "cache"), "RFF_NATIVE_KERNELS": "1"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True", "True"], out.stderr


def test_mish_without_the_kernel_source_falls_back_to_torch(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """An install that lost ``kernels/mish.c`` (package data) still trains: the pure-torch path, same values."""
    from rff_core.nn import native

    monkeypatch.setattr(native, "_SOURCE", tmp_path / "absent" / "mish.c")
    monkeypatch.setenv("RFF_KERNEL_CACHE", str(tmp_path / "cache"))
    native._library.cache_clear()
    try:
        assert not native.native_kernels_available()
        x = (torch.randn(64, 33) * 4).requires_grad_()
        y = mish(x)
        (grad,) = torch.autograd.grad(y.sum(), x)
        expected = F.mish(x)
        (want,) = torch.autograd.grad(expected.sum(), x)
        torch.testing.assert_close(y.detach(), expected.detach(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(grad, want, rtol=1e-4, atol=1e-5)
        with torch.no_grad():
            torch.testing.assert_close(mish(x), expected.detach(), rtol=1e-5, atol=1e-5)
    finally:
        native._library.cache_clear()
