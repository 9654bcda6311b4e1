"""Diffusion-QL training throughput: gradient steps per second and the FLOP rate they reach.

Measured in one process, on random data with HalfCheetah's dimensions (|S| = 17, |A| = 6, batch 256):

* ``reference`` — a literal re-statement of the public reference's formulation, written here from its
  description (anchors §1): separate ``nn.Sequential`` Q heads, ``nn.Mish``, the concatenated denoiser
  input, the time MLP run per sample, a backward pass that also computes the critic's weight gradients
  during the actor step, default (per-parameter) Adam and gradient clipping.
* ``plain`` — :class:`rff_core.agents.DiffusionQL` with ``fused_update=False``: the same mathematics (tested
  for equality of function in ``tests/core``) through autograd, with batched twin heads, fused Mish, split
  first layers and fused Adam (what the ``rff`` row was before the fused step).
* ``rff`` — :class:`rff_core.agents.DiffusionQL` as it trains (``fused_update=True``): the step's gradients
  by the hand-written backward pass of :mod:`rff_core.agents.fused_step` over preallocated buffers, equal to
  ``plain`` to float rounding (``tests/core/test_fused_step.py``).
* ``matmul`` — plain ``torch.mm`` on the step's own GEMM shapes and counts (what a perfect implementation
  would spend), and ``mm256`` — one square 256³ ``torch.mm``, the best case at these widths.

The step's FLOPs are counted analytically from the GEMMs (forward = 2·m·n·k, backward = 2 × forward for
layers needing input and weight gradients), so "fraction of matmul rate" = (step FLOPs / step time) /
(matmul FLOP/s). Output: a table on stdout and ``benchmarks/results/train_throughput.json``.

Every implementation is timed in the same process, interleaved round by round, by wall clock and by this
process's CPU time (``cpu ms/step``, ``cpu speedup``). On a machine shared with other work the CPU clock is
the steadier of the two at one thread (time slices lost to other processes are not counted; at two threads it
also counts OpenMP's spin-waiting). Compare only ratios within one run.

    python benchmarks/train_throughput.py [--steps 20] [--rounds 7] [--warmup 10] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from rff_core.agents.diffusion_ql import DiffusionQL, DiffusionQLConfig
from rff_core.data.sampler import TransitionBatch
from rff_core.diffusion import DiffusionSchedule
from rff_core.nn.native import native_kernels_available
from rff_core.reporting import format_table, write_json

STATE_DIM, ACTION_DIM, BATCH, HIDDEN, N_STEPS = 17, 6, 256, 256, 5


# --------------------------------------------------------------------------- the reference formulation
class _SinusoidalPosEmb(nn.Module):
    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = 8
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class _RefDenoiser(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.time_mlp = nn.Sequential(_SinusoidalPosEmb(), nn.Linear(16, 32), nn.Mish(), nn.Linear(32, 16))
        self.mid = nn.Sequential(
            nn.Linear(ACTION_DIM + 16 + STATE_DIM, HIDDEN), nn.Mish(),
            nn.Linear(HIDDEN, HIDDEN), nn.Mish(), nn.Linear(HIDDEN, HIDDEN), nn.Mish(),
        )
        self.final = nn.Linear(HIDDEN, ACTION_DIM)

    def forward(self, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return self.final(self.mid(torch.cat([x, self.time_mlp(t), s], dim=1)))


def _q_head() -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(STATE_DIM + ACTION_DIM, HIDDEN), nn.Mish(), nn.Linear(HIDDEN, HIDDEN), nn.Mish(),
        nn.Linear(HIDDEN, HIDDEN), nn.Mish(), nn.Linear(HIDDEN, 1),
    )


class ReferenceStep:
    """One Diffusion-QL gradient step in the reference's formulation (the baseline of this benchmark)."""

    def __init__(self) -> None:
        torch.manual_seed(0)
        self.actor, self.ema = _RefDenoiser(), _RefDenoiser()
        self.ema.load_state_dict(self.actor.state_dict())
        self.q1, self.q2 = _q_head(), _q_head()
        self.q1_t, self.q2_t = _q_head(), _q_head()
        self.q1_t.load_state_dict(self.q1.state_dict())
        self.q2_t.load_state_dict(self.q2.state_dict())
        self.s = DiffusionSchedule.create("vp", N_STEPS)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.critic_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=3e-4)
        self.step_count = 0

    def _sample(self, model: _RefDenoiser, state: torch.Tensor) -> torch.Tensor:
        s, b = self.s, state.shape[0]
        x = torch.randn(b, ACTION_DIM)
        for i in reversed(range(N_STEPS)):
            t = torch.full((b,), i, dtype=torch.long)
            eps = model(x, t, state)
            x0 = (s.sqrt_recip_alphas_cumprod[t, None] * x - s.sqrt_recipm1_alphas_cumprod[t, None] * eps).clamp(-1, 1)
            mean = s.posterior_mean_coef1[t, None] * x0 + s.posterior_mean_coef2[t, None] * x
            noise = torch.randn_like(x)
            x = mean + (1.0 - (t == 0).float())[:, None] * s.posterior_std[t, None] * noise
        return x.clamp(-1, 1)

    def update(self, batch: TransitionBatch) -> None:
        st, a, r, ns, nd = (batch.observations, batch.actions, batch.rewards, batch.next_observations,
                            batch.not_dones)
        c1, c2 = self.q1(torch.cat([st, a], 1)), self.q2(torch.cat([st, a], 1))
        na = self._sample(self.ema, ns)
        tq = torch.min(self.q1_t(torch.cat([ns, na], 1)), self.q2_t(torch.cat([ns, na], 1)))
        target = (r + nd * 0.99 * tq).detach()
        critic_loss = F.mse_loss(c1, target) + F.mse_loss(c2, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        nn.utils.clip_grad_norm_([*self.q1.parameters(), *self.q2.parameters()], 7.0)
        self.critic_opt.step()

        t = torch.randint(0, N_STEPS, (st.shape[0],))
        noise = torch.randn_like(a)
        noisy = self.s.sqrt_alphas_cumprod[t, None] * a + self.s.sqrt_one_minus_alphas_cumprod[t, None] * noise
        bc = F.mse_loss(self.actor(noisy, t, st), noise)
        new_a = self._sample(self.actor, st)
        q1n, q2n = self.q1(torch.cat([st, new_a], 1)), self.q2(torch.cat([st, new_a], 1))
        q_loss = -q1n.mean() / q2n.abs().mean().detach()
        actor_loss = bc + q_loss
        self.actor_opt.zero_grad()
        actor_loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 7.0)
        self.actor_opt.step()
        with torch.no_grad():
            for tp, p in zip([*self.q1_t.parameters(), *self.q2_t.parameters()],
                             [*self.q1.parameters(), *self.q2.parameters()], strict=True):
                tp.mul_(0.995).add_(p, alpha=0.005)
        self.step_count += 1


# --------------------------------------------------------------------------- FLOP accounting
def _gemms() -> list[tuple[int, int, int, float]]:
    """(m, k, n, multiplicity) of every GEMM in one step, multiplicity counting fwd=1, fwd+bwd=3."""
    d_in = ACTION_DIM + 16 + STATE_DIM
    denoiser = [(BATCH, d_in, HIDDEN), (BATCH, HIDDEN, HIDDEN), (BATCH, HIDDEN, HIDDEN), (BATCH, HIDDEN, ACTION_DIM)]
    q_head = [(BATCH, STATE_DIM + ACTION_DIM, HIDDEN), (BATCH, HIDDEN, HIDDEN), (BATCH, HIDDEN, HIDDEN),
              (BATCH, HIDDEN, 1)]
    out: list[tuple[int, int, int, float]] = []
    out += [(*g, 5.0) for g in denoiser]            # EMA actor chain for the TD target (no grad)
    out += [(*g, 2.0) for g in q_head]              # two target heads, forward
    out += [(*g, 2.0 * 3.0) for g in q_head]        # two online heads, forward + backward (critic step)
    out += [(*g, 3.0) for g in denoiser]            # BC term, forward + backward
    out += [(*g, 5.0 * 3.0) for g in denoiser]      # differentiable chain, forward + backward
    out += [(*g, 2.0 * 2.0) for g in q_head]        # online heads on new actions: forward + input grads
    return out


def step_flops() -> float:
    return sum(2.0 * m * k * n * mult for m, k, n, mult in _gemms())


def square_matmul_rate(size: int = HIDDEN, repeats: int = 200, clock: Callable[[], float] = time.perf_counter
                       ) -> float:
    """FLOP/s of one square ``size``³ ``torch.mm``, the best case for this CPU at these widths."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(10):
        torch.mm(a, b)
    t0 = clock()
    for _ in range(repeats):
        torch.mm(a, b)
    return 2.0 * size**3 * repeats / (clock() - t0)


def matmul_rate(repeats: int = 20, clock: Callable[[], float] = time.perf_counter) -> float:
    """FLOP/s of plain ``torch.mm`` running exactly the step's GEMMs (shapes and multiplicities)."""
    gemms = _gemms()
    mats = [(torch.randn(m, k), torch.randn(k, n), max(1, round(mult))) for m, k, n, mult in gemms]
    flops = sum(2.0 * a.shape[0] * a.shape[1] * b.shape[1] * count for a, b, count in mats)
    for a, b, _ in mats:
        torch.mm(a, b)
    best = math.inf
    for _ in range(repeats):
        t0 = clock()
        for a, b, count in mats:
            for _ in range(count):
                torch.mm(a, b)
        best = min(best, clock() - t0)
    return flops / best


# --------------------------------------------------------------------------- timing
def _batch(gen: torch.Generator) -> TransitionBatch:
    return TransitionBatch(
        observations=torch.randn(BATCH, STATE_DIM, generator=gen),
        actions=torch.rand(BATCH, ACTION_DIM, generator=gen) * 2 - 1,
        rewards=torch.randn(BATCH, 1, generator=gen),
        next_observations=torch.randn(BATCH, STATE_DIM, generator=gen),
        not_dones=torch.ones(BATCH, 1),
    )


def time_rounds(updates: dict[str, object], steps: int, warmup: int, rounds: int
                ) -> tuple[dict[str, float], dict[str, float]]:
    """Median wall-clock and CPU seconds per step of each implementation over ``rounds`` interleaved rounds.

    Interleaving (A, B, A, B, …) and taking medians keeps a burst of load from another process on this
    shared machine from landing on one implementation only.
    """
    gen = torch.Generator().manual_seed(0)
    batches = [_batch(gen) for _ in range(8)]
    for update in updates.values():
        for i in range(warmup):
            update(batches[i % 8])  # type: ignore[operator]
    wall: dict[str, list[float]] = {name: [] for name in updates}
    cpu: dict[str, list[float]] = {name: [] for name in updates}
    for _ in range(rounds):
        for name, update in updates.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(steps):
                update(batches[i % 8])  # type: ignore[operator]
            wall[name].append((time.perf_counter() - t0) / steps)
            cpu[name].append((time.process_time() - c0) / steps)
    return ({name: statistics.median(v) for name, v in wall.items()},
            {name: statistics.median(v) for name, v in cpu.items()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20, help="steps per round")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "train_throughput.json"))
    args = parser.parse_args()

    flops = step_flops()
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        rate = matmul_rate()
        square = square_matmul_rate()
        cpu_rate = matmul_rate(clock=time.process_time)
        config = DiffusionQLConfig(state_dim=STATE_DIM, action_dim=ACTION_DIM, normalize_observations=False)
        updates = {
            "reference": ReferenceStep().update,
            "plain": DiffusionQL(config, device="cpu", fused_update=False).update,
            "rff": DiffusionQL(config, device="cpu").update,
        }
        wall, cpu = time_rounds(updates, args.steps, args.warmup, args.rounds)
        for name in updates:
            sec, cpu_sec = wall[name], cpu[name]
            rows.append({
                "impl": name, "threads": threads, "ms/step": sec * 1e3, "steps/s": 1.0 / sec,
                "GFLOP/s": flops / sec / 1e9, "matmul GFLOP/s": rate / 1e9, "mm256 GFLOP/s": square / 1e9,
                "frac of matmul": flops / sec / rate, "frac of mm256": flops / sec / square,
                "speedup vs reference": wall["reference"] / sec,
                "cpu ms/step": cpu_sec * 1e3, "cpu frac of matmul": flops / cpu_sec / cpu_rate,
                "cpu speedup": cpu["reference"] / cpu_sec,
            })
        # table and JSON after every thread count, so a run cut short on a loaded machine keeps what it measured
        print(format_table(rows, title=f"Diffusion-QL step, batch {BATCH}, |S|={STATE_DIM}, |A|={ACTION_DIM}, "
                                       f"{flops / 1e9:.2f} GFLOP/step"), flush=True)
        payload = {
            "benchmark": "train_throughput",
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "torch": torch.__version__, "cpu_count": os.cpu_count()},
            "step_gflop": flops / 1e9, "steps_per_round": args.steps, "rounds": args.rounds, "warmup": args.warmup,
            "native_kernels": native_kernels_available(), "rows": rows,
        }
        print(f"written {write_json(args.out, payload)}", flush=True)


if __name__ == "__main__":
    main()
