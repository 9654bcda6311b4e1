"""What the experiments forget: seeded random trajectory subsets (Tables 1, 4) and one random task (behaviour).

Paper §4.1: "for each task, we randomly sample 1 % and 5 % of the training data to unlearn" and "in each
environment, we randomly sample one task as the behavior to unlearn".

* :func:`sample_forget_ids` draws ``k = max(1, round(fraction · n))`` of the ``n`` training trajectories
  (capped at ``n − 1`` so that D_r is never empty) without replacement. The fraction counts trajectories, not
  transitions: the paper's D4RL trajectories all have 1000 steps except early terminations, and the audit
  judges whole trajectories. Unlike TrajDeleter's code (a contiguous block before the test tail, anchors
  §2.1) the draw is random, as the paper's text says, and **stratified** like the held-out split (source
  policy, task, return decile: :mod:`rff_core.data.strata`), so D_f, D_r and the held-out set are exchangeable
  and an audit that compares them measures membership, not a difference of source or skill. The draw is keyed
  by ``(seed, fraction)`` (salt ``forget:<fraction>``), independent of the other fractions and of dataset
  order; the IDs come back in dataset order.
* :func:`choose_forget_task` draws one of the tasks present in the training data with
  ``default_rng([seed, 1])``.
"""

from __future__ import annotations

import numpy as np

from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.strata import stratified_choice

__all__ = ["choose_forget_task", "forget_count", "sample_forget_ids"]


def forget_count(n: int, fraction: float) -> int:
    """Trajectories in D_f for ``fraction`` of ``n``: ``round(fraction · n)``, at least 1 and at most ``n − 1``."""
    if n < 2:
        raise ValueError(f"need at least 2 training trajectories to split into D_f and D_r, got {n}")
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"forget fraction must be in (0, 1), got {fraction}")
    return min(max(1, round(fraction * n)), n - 1)


def sample_forget_ids(dataset: TrajectoryDataset, fraction: float, seed: int) -> tuple[str, ...]:
    """A seeded stratified sample of ``forget_count(n, fraction)`` trajectory IDs of ``dataset``, in dataset order."""
    k = forget_count(dataset.num_trajectories, fraction)
    return stratified_choice(dataset, k, seed=int(seed), salt=f"forget:{round(float(fraction) * 1_000_000)}")


def choose_forget_task(dataset: TrajectoryDataset, seed: int) -> int:
    """One task of ``dataset`` (uniform over the tasks its trajectories carry), seeded."""
    tasks = sorted({t for t in dataset.tasks if t is not None})
    if len(tasks) < 2:
        raise ValueError(f"dataset {dataset.name!r} has tasks {tasks}; forgetting one needs at least two")
    return int(tasks[int(np.random.default_rng([int(seed), 1]).integers(len(tasks)))])
