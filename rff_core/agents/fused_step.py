"""The Diffusion-QL gradient step with a hand-written backward pass over preallocated buffers.

Same mathematics as :meth:`DiffusionQL.critic_loss` / :meth:`DiffusionQL.actor_loss` followed by autograd's
backward (the *plain formulation*, kept as ``DiffusionQL(fused_update=False)`` and compared against in
``tests/core/test_fused_step.py``); only the order of floating-point operations differs. One step on a batch
(s, a, r, s′, d) of size B, with ε_θ = Linear_f ∘ (Mish ∘ Linear)×3 and the first layer in blocks
W·[x, e, s] + b = W_a·x + W_e·e_t + (W_s·s + b):

    critic   forward Q_k(s, a) for both heads k (one ``bmm`` per layer), y from the EMA chain (no grad),
             L_Q = Σ_k mean_b (Q_k − y)²,  ∂L_Q/∂Q_k = 2(Q_k − y)/B, then layer by layer
             ∂W = hᵀ·g (``bmm``),  ∂h = g·Wᵀ,  g ← ∂h ⊙ mish′(pre)
    actor    blocks j = 0..N of B rows each: block 0 is the BC term (aᵗ = √ᾱ_t a + √(1−ᾱ_t) ε at random t),
             block j ≥ 1 is reverse step t = N − j of the chain  x ← c₁·clamp(√(1/ᾱ_t)x − √(1/ᾱ_t−1)ε̂) + c₂·x + σ̃_t z.
             Blocks 0 and 1 do not depend on each other and run as one 2B-row pass, forward and backward.
             The Q-term's gradient reaches â only through the lead head (the other head is detached), so only
             that head is differentiated:  ∂L_π/∂Q_lead = −η / (B · mean|Q_other|).
             Backward runs the chain in reverse; input gradients are per block, but every weight gradient is
             one GEMM over all (N + 1)·B rows: ∂W₂ = G₂ᵀ·H₁ with G₂, H₁ stacked over blocks.
    first    ∂W_s = (Σ_j G₁ⱼ)ᵀ·s,  ∂b = Σ rows of G₁,  ∂e_t = Σ rows of G₁ in the blocks at step t
    layer    (one-hot rows for the BC block), then through the time MLP e = W_e·(L₂ ∘ Mish ∘ L₁)(sin₁₆(t)).

Symbols ↔ code:

    ==================================  =====================================================
    B, N, |A|, |S|, H                   ``b``, ``n``, ``action_dim``, ``state_dim``, ``hidden``
    block j of a row-stacked buffer     ``buf.h1[j * b:(j + 1) * b]`` (``block``, ``buf.rows``)
    pre-activations, mish(pre), mish′   ``pre``, ``h1``/``h2``/``h3``, ``d1``/``d2``/``d3``
    ε̂ (network output), layer-1 input   ``eps_t``, ``x_t``: stored transposed, [|A|, (N + 1)·B]
    clamp masks of x̂⁰ / final action    ``mask0[j − 1]``, ``mask_final``
    G_l = ∂L/∂pre_l                     ``g1``, ``g2``, ``g3``; ``g_eps_t`` = (∂L/∂ε̂)ᵀ
    ==================================  =====================================================

Shapes and kernels: products whose output (or reduction) is |A| = 6 or 1 wide are computed in their transposed
form (Wᵀ·hᵀ rather than h·W), several times faster with MKL; the hidden layers' GEMMs run without their bias and
the bias is added inside the Mish pass (:func:`rff_core.nn.mish_bias_into`, a C kernel that also writes mish′),
which saves the bias broadcast copy an ``addmm`` makes and one pass over the activations.

The random draws are taken in the plain formulation's order (EMA chain x^N, z_{N−1}..z₁; BC t, ε; actor
chain x^N, z_{N−1}..z₁; head choice), from the agent's training generator, so both paths see the same noise and
a resumed run stays bit-identical. Gradients are written into each parameter's ``.grad`` (so gradient clipping
and the fused Adam steps are the optimisers' own); with ``max_q_backup`` the TD target comes from the plain
no-grad path (same draws).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from rff_core.data.sampler import TransitionBatch
from rff_core.nn import mish_bias_into, mish_into

if TYPE_CHECKING:
    from rff_core.agents.diffusion_ql import DiffusionQL

__all__ = ["FusedStep"]


class _Buffers:
    """Every activation and gradient buffer of one step for a batch size, allocated once and reused."""

    def __init__(self, batch: int, state_dim: int, action_dim: int, hidden: int, n: int, heads: int,
                 device: torch.device, dtype: torch.dtype) -> None:
        float_dtype = dtype

        def empty(*shape: int, dtype: torch.dtype = float_dtype) -> torch.Tensor:
            return torch.empty(shape, device=device, dtype=dtype)

        rows = (n + 1) * batch
        # actor: n + 1 blocks of B rows (block 0 = BC, block j = reverse step t = n − j)
        # [|A|, rows] (transposed): GEMMs with an output or reduction of width |A| run several times faster
        # as Wᵀ-side products on this layout (a 6-wide output is a poor GEMM shape)
        self.x_t = empty(action_dim, rows)
        self.pre = empty(2 * batch, hidden)
        self.h1, self.d1, self.h2, self.d2, self.h3, self.d3 = (empty(rows, hidden) for _ in range(6))
        self.eps_t = empty(action_dim, rows)
        self.g1, self.g2, self.g3 = (empty(rows, hidden) for _ in range(3))
        self.g_h = empty(2 * batch, hidden)
        self.g_eps_t = empty(action_dim, rows)
        self.mask0 = empty(n, batch, action_dim, dtype=torch.bool)
        self.one_hot = empty(batch, n)
        # EMA chain (no grad)
        self.e_pre = empty(batch, hidden)
        self.e_h = empty(batch, hidden)
        self.e_x = empty(batch, action_dim)
        self.e_eps_t = empty(action_dim, batch)
        # critics: [heads, B, ·]
        self.c_x = empty(batch, state_dim + action_dim)
        self.c_pre = empty(heads, batch, hidden)
        self.c_h1, self.c_d1, self.c_h2, self.c_d2, self.c_h3, self.c_d3 = (empty(heads, batch, hidden)
                                                                              for _ in range(6))
        self.c_g = empty(heads, batch, hidden)
        self.c_gh = empty(heads, batch, hidden)
        self.q_t = empty(heads, 1, batch)
        self.t_x = empty(batch, state_dim + action_dim)
        self.t_h = empty(heads, batch, hidden)
        self.t_q_t = empty(heads, 1, batch)
        # Q-term through the updated critic (lead head backward only)
        self.q_h1, self.q_d1, self.q_h2, self.q_d2, self.q_h3, self.q_d3 = (empty(heads, batch, hidden)
                                                                            for _ in range(6))
        self.q_new_t = empty(heads, 1, batch)
        self.q_g = empty(batch, hidden)
        self.q_gh = empty(batch, hidden)
        self._views: dict[tuple[str, int, int], torch.Tensor] = {}

    def rows(self, lo: int, hi: int, *names: str) -> list[torch.Tensor]:
        """Rows ``lo:hi`` of the named row-stacked buffers (the scratch buffers ``pre`` and ``g_h``: their first
        ``hi − lo`` rows); views made once and reused, the step takes hundreds of them."""
        return [self._view(name, lo, hi, by_columns=False) for name in names]

    def cols(self, lo: int, hi: int, name: str) -> torch.Tensor:
        """Columns ``lo:hi`` of a ``[|A|, rows]`` buffer."""
        return self._view(name, lo, hi, by_columns=True)

    def _view(self, name: str, lo: int, hi: int, *, by_columns: bool) -> torch.Tensor:
        key = (name, lo, hi)
        view = self._views.get(key)
        if view is None:
            full = getattr(self, name)
            if by_columns:
                view = full[:, lo:hi]
            elif name in ("pre", "g_h"):
                view = full[: hi - lo]
            else:
                view = full[lo:hi]
            self._views[key] = view
        return view


class FusedStep:
    """Computes one Diffusion-QL step's losses and writes every gradient, for :meth:`DiffusionQL.update`."""

    def __init__(self, agent: DiffusionQL) -> None:
        self.agent = agent
        self._buffers: dict[tuple[int, torch.dtype], _Buffers] = {}
        self._grads: dict[int, tuple[torch.nn.Parameter, torch.Tensor]] = {}

    def _buf(self, batch: int) -> _Buffers:
        dtype = self.agent.actor.in_bias.dtype
        buf = self._buffers.get((batch, dtype))
        if buf is None:
            cfg = self.agent.config
            buf = _Buffers(batch, cfg.state_dim, cfg.action_dim, cfg.hidden_dim, cfg.n_diffusion_steps,
                           self.agent.critic.heads, self.agent.device, dtype)
            self._buffers = {(batch, dtype): buf}  # one shape at a time: a new batch size replaces the old
        return buf

    def _grad(self, p: torch.nn.Parameter) -> torch.Tensor:
        """The parameter's persistent gradient buffer, (re)attached as ``p.grad``."""
        entry = self._grads.get(id(p))
        if entry is None or entry[0] is not p or entry[1].shape != p.shape or entry[1].dtype != p.dtype:
            entry = (p, torch.empty_like(p, memory_format=torch.contiguous_format))
            self._grads[id(p)] = entry
        g = entry[1]
        p.grad = g
        return g

    # ------------------------------------------------------------------ time features
    @staticmethod
    def _time_forward(actor: torch.nn.Module) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(W_e·e for every t [N, H], the time MLP's hidden pre-activation, its mish and mish′)."""
        pre = torch.addmm(actor.time_in.bias, actor._step_embedding, actor.time_in.weight.t())
        hidden, deriv = torch.empty_like(pre), torch.empty_like(pre)
        mish_into(pre, hidden, deriv)
        emb = torch.addmm(actor.time_out.bias, hidden, actor.time_out.weight.t())
        return emb @ actor.in_time.t(), emb, hidden, deriv

    # ------------------------------------------------------------------ EMA chain (no grad)
    def _ema_chain(self, buf: _Buffers, next_obs: torch.Tensor, noise: list[torch.Tensor]) -> torch.Tensor:
        agent, cfg = self.agent, self.agent.config
        ema, m, n = agent.ema_actor, cfg.max_action, cfg.n_diffusion_steps
        tf = self._time_forward(ema)[0]
        sf = torch.addmm(ema.in_bias, next_obs, ema.in_state.t())
        w_a, w2, w3 = ema.in_action.t(), ema.layer2.weight.t(), ema.layer3.weight.t()
        x = noise[0]
        for t in range(n - 1, -1, -1):
            c = agent.schedule.scalars(t)
            torch.addmm(sf, x, w_a, out=buf.e_pre)
            mish_bias_into(buf.e_pre, tf[t], buf.e_h)
            torch.mm(buf.e_h, w2, out=buf.e_pre)
            mish_bias_into(buf.e_pre, ema.layer2.bias, buf.e_h)
            torch.mm(buf.e_h, w3, out=buf.e_pre)
            mish_bias_into(buf.e_pre, ema.layer3.bias, buf.e_h)
            torch.addmm(ema.final.bias[:, None], ema.final.weight, buf.e_h.t(), out=buf.e_eps_t)
            x0 = torch.sub(x * c.sqrt_recip_alphas_cumprod, buf.e_eps_t.t(), alpha=c.sqrt_recipm1_alphas_cumprod)
            x0 = x0.clamp_(-m, m)
            x = torch.add(x0.mul_(c.posterior_mean_coef1), x, alpha=c.posterior_mean_coef2)
            if t > 0:
                x.add_(noise[n - t], alpha=c.posterior_std)
        return x.clamp_(-m, m)

    # ------------------------------------------------------------------ critic pieces
    @staticmethod
    def _critic_forward(critic: torch.nn.Module, x: torch.Tensor, h1: torch.Tensor, d1: torch.Tensor | None,
                        h2: torch.Tensor, d2: torch.Tensor | None, h3: torch.Tensor, d3: torch.Tensor | None,
                        pre: torch.Tensor, q_t: torch.Tensor) -> torch.Tensor:
        """Both heads on the shared input ``x`` [B, |S|+|A|]; mish′ saved where buffers are given; Q as a
        ``[heads, B, 1]`` view of ``q_t`` ([heads, 1, B]: the width-1 output layer as a Wᵀ·hᵀ product)."""
        heads = critic.heads
        torch.bmm(x.unsqueeze(0).expand(heads, -1, -1), critic.layer1.weight, out=pre)
        mish_bias_into(pre, critic.layer1.bias, h1, d1)
        torch.bmm(h1, critic.layer2.weight, out=pre)
        mish_bias_into(pre, critic.layer2.bias, h2, d2)
        torch.bmm(h2, critic.layer3.weight, out=pre)
        mish_bias_into(pre, critic.layer3.bias, h3, d3)
        torch.baddbmm(critic.final.bias, critic.final.weight.transpose(1, 2), h3.transpose(1, 2), out=q_t)
        return q_t.transpose(1, 2)

    def _critic_step(self, buf: _Buffers, batch: TransitionBatch, next_action: torch.Tensor | None,
                     target: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """L_Q, Q(s, a) and y; writes the critic's gradients."""
        agent, cfg = self.agent, self.agent.config
        critic, tcrit = agent.critic, agent.critic_target
        torch.cat([batch.observations, batch.actions], dim=1, out=buf.c_x)
        q = self._critic_forward(critic, buf.c_x, buf.c_h1, buf.c_d1, buf.c_h2, buf.c_d2, buf.c_h3, buf.c_d3,
                                 buf.c_pre, buf.q_t)
        if target is None:
            assert next_action is not None
            torch.cat([batch.next_observations, next_action], dim=1, out=buf.t_x)
            t_pre = buf.c_g  # free until the backward pass
            target_q = self._critic_forward(tcrit, buf.t_x, buf.t_h, None, buf.t_h, None, buf.t_h, None,
                                            t_pre, buf.t_q_t).min(dim=0).values
            target = batch.rewards + batch.not_dones * cfg.gamma * target_q
        diff = q - target.unsqueeze(0)
        b = q.shape[1]
        loss = diff.pow(2).mean(dim=(1, 2)).sum()
        g_q = diff.mul_(2.0 / b)  # ∂L_Q/∂Q_k, [heads, B, 1]
        c_layers = (critic.layer1, critic.layer2, critic.layer3, critic.final)
        # final layer: ∂W_f = h₃ᵀ·g_q, ∂h₃ = g_q·W_fᵀ (rank one), then through mish
        torch.bmm(g_q.transpose(1, 2), buf.c_h3, out=self._grad(critic.final.weight).transpose(1, 2))
        torch.sum(g_q, dim=1, keepdim=True, out=self._grad(critic.final.bias))
        g = buf.c_g
        torch.mul(g_q, critic.final.weight.transpose(1, 2), out=g).mul_(buf.c_d3)
        inputs = (buf.c_x, buf.c_h1, buf.c_h2)
        derivs = (None, buf.c_d1, buf.c_d2)
        for layer_index in (2, 1, 0):
            layer = c_layers[layer_index]
            x_in = inputs[layer_index]
            if x_in.dim() == 2:
                x_in = x_in.unsqueeze(0).expand(critic.heads, -1, -1)
            torch.bmm(x_in.transpose(1, 2), g, out=self._grad(layer.weight))
            torch.sum(g, dim=1, keepdim=True, out=self._grad(layer.bias))
            deriv = derivs[layer_index]
            if deriv is not None:
                torch.bmm(g, layer.weight.transpose(1, 2), out=buf.c_gh)
                torch.mul(buf.c_gh, deriv, out=g)
        return loss, q, target

    # ------------------------------------------------------------------ the step
    def critic_part(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Draw the EMA chain's noise, compute y, L_Q and write the critic's gradients: (L_Q, Q(s, a), y)."""
        agent, cfg = self.agent, self.agent.config
        b = batch.observations.shape[0]
        buf = self._buf(b)
        gen = agent.train_generator
        if cfg.max_q_backup:
            target = agent.td_target(batch)
            return self._critic_step(buf, batch, None, target)
        noise = [_randn(b, cfg.action_dim, batch.actions, gen) for _ in range(cfg.n_diffusion_steps)]
        next_action = self._ema_chain(buf, batch.next_observations, noise)
        return self._critic_step(buf, batch, next_action, None)

    def actor_part(self, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Draw the BC and chain noise and the head choice, compute (L_π, L_bc, L_q) through the *current*
        critic (call after the critic's optimiser step) and write the actor's gradients."""
        agent, cfg = self.agent, self.agent.config
        actor, critic, sched = agent.actor, agent.critic, agent.schedule
        s, a = batch.observations, batch.actions
        b, n, m, n_act = s.shape[0], cfg.n_diffusion_steps, cfg.max_action, cfg.action_dim
        buf = self._buf(b)
        gen = agent.train_generator

        def block(t: torch.Tensor, j: int) -> torch.Tensor:
            return t[j * b:(j + 1) * b]

        def block_t(t: torch.Tensor, j: int) -> torch.Tensor:  # block j of a [|A|, rows] buffer, as [B, |A|]
            return t[:, j * b:(j + 1) * b].t()

        # draws, in the plain formulation's order: BC (t, ε), chain (x^N, z_{N−1}..z₁), then the head choice
        steps = torch.randint(0, n, (b,), generator=gen, device=s.device)
        bc_noise = _randn(b, n_act, a, gen)
        chain_noise = [_randn(b, n_act, a, gen) for _ in range(n)]
        swap = bool(torch.rand((), generator=gen, device=s.device) > 0.5)

        # ---- forward: block 0 (BC) and block 1 (first reverse step) as one 2B-row pass
        tf, emb, t_hidden, t_deriv = self._time_forward(actor)
        sf = torch.addmm(actor.in_bias, s, actor.in_state.t())
        buf.one_hot.copy_(steps[:, None] == torch.arange(n, device=s.device))
        torch.add(sched.sqrt_alphas_cumprod[steps, None] * a, sched.sqrt_one_minus_alphas_cumprod[steps, None]
                  * bc_noise, out=block_t(buf.x_t, 0))
        block_t(buf.x_t, 1).copy_(chain_noise[0])
        w_a = actor.in_action.t()
        torch.addmm(sf, buf.one_hot, tf, out=block(buf.pre, 0)).addmm_(block_t(buf.x_t, 0), w_a)
        torch.add(sf, tf[n - 1], out=block(buf.pre, 1)).addmm_(block_t(buf.x_t, 1), w_a)
        self._trunk(buf, 0, 2 * b, None)
        final_x = torch.empty_like(bc_noise)
        for j in range(1, n + 1):
            t = n - j
            x_j = block_t(buf.x_t, j)
            if j > 1:
                torch.addmm(sf, x_j, w_a, out=block(buf.pre, 0))
                self._trunk(buf, j * b, (j + 1) * b, tf[t])
            c = sched.scalars(t)
            x0 = torch.sub(x_j * c.sqrt_recip_alphas_cumprod, block_t(buf.eps_t, j),
                           alpha=c.sqrt_recipm1_alphas_cumprod)
            torch.le(x0.abs(), m, out=buf.mask0[j - 1])  # clamp's gradient mask: −m ≤ x̂⁰ ≤ m
            x0.clamp_(-m, m)
            out = block_t(buf.x_t, j + 1) if j < n else final_x
            torch.add(x0.mul_(c.posterior_mean_coef1), x_j, alpha=c.posterior_mean_coef2, out=out)
            if t > 0:
                out.add_(chain_noise[n - t], alpha=c.posterior_std)
        mask_final = final_x.abs() <= m
        new_actions = final_x.clamp(-m, m)

        bc_diff = block_t(buf.eps_t, 0) - bc_noise
        bc = bc_diff.pow(2).mean()
        torch.mul(bc_diff, 2.0 / bc_diff.numel(), out=block_t(buf.g_eps_t, 0))

        # ---- Q-term: both heads forward, the lead head backward to â only
        torch.cat([s, new_actions], dim=1, out=buf.t_x)
        q_new = self._critic_forward(critic, buf.t_x, buf.q_h1, buf.q_d1, buf.q_h2, buf.q_d2, buf.q_h3, buf.q_d3,
                                     buf.c_pre, buf.q_new_t)
        lead, other = (0, 1) if swap else (1, 0)
        other_mean = q_new[other].abs().mean()
        q_loss = -q_new[lead].mean() / other_mean
        actor_loss = bc + cfg.eta * q_loss
        coef = -cfg.eta / (b * other_mean)  # ∂L_π/∂Q_lead(s_b, â_b), the same for every b
        g = buf.q_g
        torch.mul(buf.q_d3[lead], critic.final.weight[lead].t() * coef, out=g)
        for layer, deriv in ((critic.layer3, buf.q_d2), (critic.layer2, buf.q_d1)):
            torch.mm(g, layer.weight[lead].t(), out=buf.q_gh)
            torch.mul(buf.q_gh, deriv[lead], out=g)
        # ∂L/∂x as [|A|, B] throughout the chain's backward (the Wᵀ-side products of the layout note)
        g_x = torch.mm(critic.layer1.weight[lead, cfg.state_dim:], g.t()).mul_(mask_final.t())

        # ---- backward through the chain, last reverse step first; blocks 1 and 0 together at the end
        for j in range(n, 0, -1):
            c = sched.scalars(n - j)
            g_x0 = (g_x * c.posterior_mean_coef1).mul_(buf.mask0[j - 1].t())
            torch.mul(g_x0, -c.sqrt_recipm1_alphas_cumprod, out=buf.g_eps_t[:, j * b:(j + 1) * b])
            if j > 1:
                g_x = torch.add(g_x * c.posterior_mean_coef2, g_x0, alpha=c.sqrt_recip_alphas_cumprod)
                self._trunk_backward(buf, j * b, (j + 1) * b)
                g_x.add_(torch.mm(actor.in_action.t(), block(buf.g1, j).t()))
        self._trunk_backward(buf, 0, 2 * b)

        # ---- weight gradients: one GEMM per layer over all (N + 1)·B rows
        torch.mm(buf.g_eps_t, buf.h3, out=self._grad(actor.final.weight))
        torch.sum(buf.g_eps_t, dim=1, out=self._grad(actor.final.bias))
        torch.mm(buf.g3.t(), buf.h2, out=self._grad(actor.layer3.weight))
        torch.sum(buf.g3, dim=0, out=self._grad(actor.layer3.bias))
        torch.mm(buf.g2.t(), buf.h1, out=self._grad(actor.layer2.weight))
        torch.sum(buf.g2, dim=0, out=self._grad(actor.layer2.bias))
        # (written to a [|A|, H] temporary: an ``out=`` transposed view would make torch swap the operands back
        # into the slow 6-wide shape)
        self._grad(actor.in_action).copy_(torch.mm(buf.x_t, buf.g1).t())
        per_block = buf.g1.view(n + 1, b, -1)
        block_sums = per_block.sum(dim=1)  # [N + 1, H]
        torch.sum(block_sums, dim=0, out=self._grad(actor.in_bias))
        self._grad(actor.in_state).copy_(torch.mm(s.t(), per_block.sum(dim=0)).t())
        # ∂(W_e·e_t): one-hot rows of the BC block, and block j ≥ 1 is step t = N − j
        g_tf = torch.addmm(block_sums[1:].flip(0), buf.one_hot.t(), block(buf.g1, 0))
        torch.mm(g_tf.t(), emb, out=self._grad(actor.in_time))
        g_emb = g_tf @ actor.in_time
        torch.mm(g_emb.t(), t_hidden, out=self._grad(actor.time_out.weight))
        torch.sum(g_emb, dim=0, out=self._grad(actor.time_out.bias))
        g_hidden = (g_emb @ actor.time_out.weight).mul_(t_deriv)
        torch.mm(g_hidden.t(), actor._step_embedding, out=self._grad(actor.time_in.weight))
        torch.sum(g_hidden, dim=0, out=self._grad(actor.time_in.bias))
        return actor_loss, bc, q_loss

    def _trunk(self, buf: _Buffers, lo: int, hi: int, first_bias: torch.Tensor | None) -> None:
        """Layer 1 (its pre-activation in ``buf.pre``, less ``first_bias`` if given) to the output, rows ``lo:hi``."""
        actor = self.agent.actor
        pre, h1, d1, h2, d2, h3, d3 = buf.rows(lo, hi, "pre", "h1", "d1", "h2", "d2", "h3", "d3")
        if first_bias is None:
            mish_into(pre, h1, d1)
        else:
            mish_bias_into(pre, first_bias, h1, d1)
        torch.mm(h1, actor.layer2.weight.t(), out=pre)
        mish_bias_into(pre, actor.layer2.bias, h2, d2)
        torch.mm(h2, actor.layer3.weight.t(), out=pre)
        mish_bias_into(pre, actor.layer3.bias, h3, d3)
        torch.addmm(actor.final.bias[:, None], actor.final.weight, h3.t(), out=buf.cols(lo, hi, "eps_t"))

    def _trunk_backward(self, buf: _Buffers, lo: int, hi: int) -> None:
        """From ∂L/∂ε̂ (``buf.g_eps_t``) to ∂L/∂pre of every layer (``g3``, ``g2``, ``g1``) for rows ``lo:hi``."""
        actor = self.agent.actor
        g_h, d1, d2, d3, g1, g2, g3 = buf.rows(lo, hi, "g_h", "d1", "d2", "d3", "g1", "g2", "g3")
        torch.mm(buf.cols(lo, hi, "g_eps_t").t(), actor.final.weight, out=g_h)
        torch.mul(g_h, d3, out=g3)
        torch.mm(g3, actor.layer3.weight, out=g_h)
        torch.mul(g_h, d2, out=g2)
        torch.mm(g2, actor.layer2.weight, out=g_h)
        torch.mul(g_h, d1, out=g1)


def _randn(rows: int, cols: int, like: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    return torch.randn((rows, cols), generator=generator, device=like.device, dtype=like.dtype)
