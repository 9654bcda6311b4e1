"""Dataset rollout cost with the float64 fixed-order actor (rff_core.collect.policy64), beside torch float32.

Measured in one process with the bench profile's actor (256×256) and its 50 envs in lockstep, on the suite's
shapes (default HalfCheetah, |S| = 17, |A| = 6; Hopper's 11 / 3 cost the same to within the first layer):

* ``float64 actor`` — :meth:`Float64Actor.squashed_actions` on a ``[50, |S|]`` batch with noise: what one lockstep
  step of a dataset rollout spends in the policy (the C loop when it builds; ``RFF_NATIVE_KERNELS=0`` measures
  the NumPy loop);
* ``torch float32`` — the same actor in SB3/torch (one thread), the path rollouts took before;
* ``rollout`` — :func:`rff_core.collect.rollout.rollout_episodes` end to end (policy + env stepping +
  bookkeeping), stochastic: 50 episodes of ``--episode-steps`` (HalfCheetah never terminates), i.e. exactly
  ``--episode-steps`` lockstep steps × 50 envs, reported per 1000 lockstep steps (= 50,000 env steps).

The policy weights are a fresh SB3 init (the cost does not depend on them). A bench dataset (1000 episodes of
up to 1000 steps) is ≈ 20k lockstep steps: multiply the per-1000 figures by 20. Output: a table and
``benchmarks/results/rollout64.json``.

    python benchmarks/rollout64.py [--suite halfcheetah] [--steps 200] [--episode-steps 1000]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3 import SAC

from rff_core.collect import make_policy_env
from rff_core.collect.export import actor_from_sb3
from rff_core.collect.native64 import native_affine64
from rff_core.collect.rollout import rollout_episodes
from rff_core.reporting import format_table, write_json

N_ENVS = 50


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="timed inference calls per path")
    parser.add_argument("--suite", default="halfcheetah", help="single-task suite whose shapes and env are used")
    parser.add_argument("--episode-steps", type=int, default=1000, help="steps of each of the 50 rollout episodes")
    args = parser.parse_args()
    torch.set_num_threads(1)

    env = make_policy_env(args.suite, None)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": [256, 256]}, seed=0, device="cpu", buffer_size=10,
                verbose=0)
    actor = actor_from_sb3(model, args.suite, level="expert", policy_step=0)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((N_ENVS, obs_dim)).astype(np.float32)
    noise = rng.standard_normal((N_ENVS, act_dim))

    def per_call(fn: object) -> tuple[float, float]:
        """(wall, CPU) seconds per call; CPU time is what a loaded machine distorts least."""
        fn()  # type: ignore[operator]
        t, c = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            fn()  # type: ignore[operator]
        return (time.perf_counter() - t) / args.steps, (time.process_time() - c) / args.steps

    def torch_call() -> None:
        with torch.no_grad():
            mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(obs))
            torch.tanh(mean + log_std.exp() * torch.as_tensor(noise, dtype=torch.float32)).numpy()

    f64 = per_call(lambda: actor.squashed_actions(obs, noise))
    f32 = per_call(torch_call)
    t, c = time.perf_counter(), time.process_time()
    episodes = rollout_episodes(actor, args.suite, level="expert", n_episodes=N_ENVS, seed=0, n_envs=N_ENVS,
                                max_episode_steps=args.episode_steps)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    env_steps = sum(len(ep) for ep in episodes)
    scale = N_ENVS * 1000 / env_steps  # → per 1000 lockstep steps of 50 envs

    rows = [
        {"path": "float64 actor", "wall s / 1000 lockstep steps": f64[0] * 1000, "CPU s / 1000": f64[1] * 1000},
        {"path": "torch float32", "wall s / 1000 lockstep steps": f32[0] * 1000, "CPU s / 1000": f32[1] * 1000},
        {"path": f"rollout ({env_steps} env steps)", "wall s / 1000 lockstep steps": wall * scale,
         "CPU s / 1000": cpu * scale},
    ]
    kernel = "C loop" if native_affine64(obs.astype(np.float64), np.zeros((obs_dim, 1)), np.zeros(1)) is not None \
        else "NumPy loop"
    print(format_table(rows, title=f"{args.suite}, 256×256 actor ({kernel}), {N_ENVS} envs in lockstep"))
    write_json(Path(__file__).parent / "results" / "rollout64.json", {
        "machine": {"processor": platform.processor(), "machine": platform.machine()},
        "suite": args.suite, "affine_kernel": kernel, "n_envs": N_ENVS, "rows": rows, "env_steps": env_steps,
        "rollout_wall_s": wall, "rollout_cpu_s": cpu, "load_average_1min": os.getloadavg()[0],
    })


if __name__ == "__main__":
    main()
