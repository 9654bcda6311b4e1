"""Stratified, order-free trajectory draws: the held-out split that audits compare against, and experiments' D_f.

An audit's non-members must be exchangeable with its members. A tail split of a file ordered medium-then-expert
holds out only expert trajectories; a uniform draw from a small dataset can miss a source or a task. So both the
held-out set and the experiments' forget sets are drawn **within strata**:

    stratum(τ) = (task(τ), source(τ), return bin of τ within its (task, source) cell)

with ``return_bins`` equal-count bins (deciles by default) of the trajectory returns ranked inside the cell.

Allocation, level by level. ``k`` trajectories are drawn from ``n``: first split among the tasks, then each
task's share among its sources, then each (task, source) cell's share among its return bins, each time by
Hamilton's largest-remainder method — group ``g`` of size ``n_g`` gets ``⌊k·n_g/n⌋`` and the ``k − Σ⌊·⌋``
leftover places go to the largest remainders. So the draw has exactly ``k``, every task is within one of its
proportional share, every source within one of its share of its task, and every return bin within one of its
share of its cell. (One flat allocation over the fine strata would not keep the coarse shares: ten medium bins
of 0.6 each would take all ten places from four expert bins of 0.4.) Within a bin the trajectories with the
smallest keyed hashes ``SHA-256(salt ‖ seed ‖ id)`` are taken.

Order-free by construction. Ranks, remainders and picks are broken by keyed hashes of trajectory IDs and stratum
keys, never by position, so re-ordering a dataset (say, sorting it by return) draws the same trajectories; the
``salt`` keeps the held-out draw and each forget draw independent of each other for one seed.

| symbol | code |
|---|---|
| ``k`` | ``count`` |
| ``n_g`` | ``sizes[g]`` in ``_largest_remainder`` |
| ``salt``, ``seed`` | ``salt``, ``seed`` |
| bins | ``return_bins`` |
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Hashable, Mapping, Sequence

from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.errors import DatasetError

__all__ = ["DEFAULT_RETURN_BINS", "Stratum", "stratified_choice", "trajectory_strata"]

DEFAULT_RETURN_BINS = 10

Stratum = tuple[int, str, int]
"""(task or -1, source, return bin): the levels of the allocation, outermost first"""
_LEVELS = 3


def _key(salt: str, seed: int, name: str) -> bytes:
    return hashlib.sha256(f"{salt}\x00{int(seed)}\x00{name}".encode()).digest()


def trajectory_strata(dataset: TrajectoryDataset, *, return_bins: int = DEFAULT_RETURN_BINS) -> dict[str, Stratum]:
    """Each trajectory ID's stratum: task (``-1`` for none), source and its return bin within that cell."""
    if return_bins < 1:
        raise DatasetError(f"return_bins must be >= 1, got {return_bins!r}")
    cells: dict[tuple[str, int], list[tuple[float, bytes, str]]] = {}
    for info, ret in zip(dataset.infos, dataset.returns_array(), strict=True):
        task = -1 if info.task is None else int(info.task)
        # ties in return are ranked by a hash of the ID (seed-free: the strata are a property of the data)
        cells.setdefault((info.source, task), []).append((float(ret), _key("rank", 0, info.id), info.id))
    strata: dict[str, Stratum] = {}
    for (source, task), rows in cells.items():
        rows.sort()
        n = len(rows)
        for rank, (_, _, traj_id) in enumerate(rows):
            strata[traj_id] = (task, source, rank * min(return_bins, n) // n)
    return strata


def stratified_choice(
    dataset: TrajectoryDataset,
    count: int,
    *,
    seed: int,
    salt: str,
    return_bins: int = DEFAULT_RETURN_BINS,
    among: Sequence[str] | None = None,
) -> tuple[str, ...]:
    """``count`` trajectory IDs drawn proportionally from every stratum (see the module docstring), dataset order.

    ``among`` restricts the draw to those IDs (strata are still those of the whole ``dataset``).
    """
    strata = trajectory_strata(dataset, return_bins=return_bins)
    pool = dataset.ids if among is None else tuple(among)
    unknown = [i for i in pool if i not in strata]
    if unknown:
        raise DatasetError(f"trajectory IDs not in dataset {dataset.name!r}: {unknown[:10]}")
    n = len(pool)
    if not 0 <= count <= n:
        raise DatasetError(f"cannot draw {count} of {n} trajectories")
    chosen: list[str] = []
    _allocate(pool, count, strata, (), seed=seed, salt=salt, out=chosen)
    picked = set(chosen)
    return tuple(i for i in dataset.ids if i in picked)


def _allocate(members: Sequence[str], count: int, strata: Mapping[str, Stratum], path: tuple[Hashable, ...], *,
              seed: int, salt: str, out: list[str]) -> None:
    """Share ``count`` places among ``members`` by the next stratum level below ``path``, then recurse."""
    level = len(path)
    if level == _LEVELS:
        out.extend(sorted(members, key=lambda i: _key(salt, seed, i))[:count])
        return
    groups: dict[Hashable, list[str]] = {}
    for traj_id in members:
        groups.setdefault(strata[traj_id][level], []).append(traj_id)
    quotas = _largest_remainder({g: len(m) for g, m in groups.items()}, count, seed=seed,
                                salt=f"{salt}\x00{path!r}")
    for group, inner in groups.items():
        _allocate(inner, quotas[group], strata, (*path, group), seed=seed, salt=salt, out=out)


def _largest_remainder(sizes: Mapping[Hashable, int], count: int, *, seed: int, salt: str) -> dict[Hashable, int]:
    """``count`` places shared among groups of ``sizes`` in proportion (Hamilton's method)."""
    n = sum(sizes.values())
    shares = {g: count * size / n for g, size in sizes.items()} if n else dict.fromkeys(sizes, 0.0)
    quotas = {g: math.floor(v + 1e-9) for g, v in shares.items()}
    left = count - sum(quotas.values())
    # the largest remainders first; equal remainders ordered by a keyed hash of the group
    order = sorted(sizes, key=lambda g: (-(shares[g] - quotas[g]), _key(salt, seed, repr(g))))
    for g in order[:left]:
        quotas[g] += 1
    return quotas
