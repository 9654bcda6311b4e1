"""TrajAuditor's shadow agents, prepared once per (model version, retain dataset) and reusable from disk.

Procedure (anchors §2.5): shadow j (j = 0…count−1) is a copy of the *fully trained* agent fine-tuned for
``steps`` ordinary Diffusion-QL updates on D_r (the retain / train trajectories), with its own seed
``seed + j``. Batches are uniform with replacement (``TransitionSampler.sample``) of the agent's own batch
size unless ``batch_size`` says otherwise.

A :class:`ShadowSet` records the fingerprint of the agent it was made from (:func:`agent_fingerprint`)
and of D_r (``TrajectoryDataset.fingerprint``); using it with another model or dataset raises
:class:`ShadowMismatchError`. On disk it is a directory::

    shadowset.json    format, both fingerprints, the ShadowConfig, seeds, each shadow's fingerprint, timings
    shadow_00/ …      one agent checkpoint per shadow (``save_agent``: safetensors + JSON, never pickle)

written to a sibling temporary directory and renamed into place; loading checks every shadow's
fingerprint against the record.

Reference symbol ↔ code name:

    ==============================  ==========================================
    shadow_model_size = 5           ``ShadowConfig.count``
    num_of_training_shadow = 5000   ``ShadowConfig.steps``
    copy.deepcopy(algorithm_fully)  ``clone_agent(original, seed=seed + j)``
    train_episodes                  ``retain`` (D_r)
    ./shadow_model/                 :meth:`ShadowSet.save` / :meth:`ShadowSet.load`
    ==============================  ==========================================

Departures from the reference:

1. Each shadow starts with fresh Adam optimisers and fresh RNG streams (``clone_agent``); the reference's
   deep copy keeps the trained agent's optimiser moments.
2. The reference loads whatever it finds in ``./shadow_model/`` without checking what it was made for; a
   ShadowSet refuses a model or dataset whose fingerprint differs, and a config that differs.
3. Explicit seeds (``seed + j``) for weights' updates and batches; the reference uses global RNGs.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from rff_core.agents.checkpoint import load_agent_set, save_agent_set
from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.audit.fingerprint import agent_fingerprint
from rff_core.data.dataset import TrajectoryDataset
from rff_core.data.sampler import TransitionSampler
from rff_core.unlearning.base import clone_agent

__all__ = ["SHADOW_SET_FORMAT", "ShadowConfig", "ShadowMismatchError", "ShadowSet"]

SHADOW_SET_FORMAT = "rff-shadow-set/1"
_MANIFEST = "shadowset.json"

ShadowProgress = Callable[[int, int], None]
"""Called as ``progress(shadow_index, steps_done)`` after every update."""


class ShadowMismatchError(ValueError):
    """A shadow set is used with a model, dataset or configuration it was not made for."""


@dataclass(frozen=True)
class ShadowConfig:
    """How the shadow agents are made."""

    count: int = 5
    """Number of shadow agents (the reference's shadow_model_size)."""
    steps: int = 5000
    """Diffusion-QL updates per shadow on D_r (the reference's num_of_training_shadow)."""
    seed: int = 0
    """Shadow j uses seed ``seed + j`` (its RNG streams and its batch sampler)."""
    batch_size: int | None = None
    """Transitions per update; None = the trained agent's own ``config.batch_size`` (the reference's)."""

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"shadow count must be >= 1, got {self.count}")
        if self.steps < 0:
            raise ValueError(f"shadow steps must be >= 0, got {self.steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"shadow batch_size must be >= 1 or None, got {self.batch_size}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class ShadowSet:
    """Shadow agents plus the identities of the model and retain dataset they were made for."""

    agents: tuple[DiffusionQL, ...]
    config: ShadowConfig
    source_fingerprint: str
    """:func:`agent_fingerprint` of the fully trained agent the shadows were copied from."""
    dataset_fingerprint: str
    """``fingerprint()`` of the retain dataset D_r they were fine-tuned on."""
    shadow_fingerprints: tuple[str, ...]
    train_seconds: float

    # ------------------------------------------------------------------ making
    @classmethod
    def train(
        cls,
        original: DiffusionQL,
        retain: TrajectoryDataset,
        config: ShadowConfig | None = None,
        *,
        progress: ShadowProgress | None = None,
    ) -> ShadowSet:
        """Fine-tune ``config.count`` copies of ``original`` on ``retain`` (``original`` is not modified)."""
        config = config or ShadowConfig()
        source = agent_fingerprint(original)
        start = time.perf_counter()
        agents = []
        for j in range(config.count):
            seed = config.seed + j
            shadow = clone_agent(original, seed=seed)
            generator = torch.Generator(device=shadow.device).manual_seed(seed)
            batch_size = config.batch_size or shadow.config.batch_size
            sampler = TransitionSampler(retain, batch_size, generator, device=shadow.device)
            for step in range(config.steps):
                shadow.update(sampler.sample())
                if progress is not None:
                    progress(j, step + 1)
            agents.append(shadow)
        seconds = time.perf_counter() - start
        if agent_fingerprint(original) != source:
            raise RuntimeError("training the shadows modified the original agent")
        return cls(
            agents=tuple(agents),
            config=config,
            source_fingerprint=source,
            dataset_fingerprint=retain.fingerprint(),
            shadow_fingerprints=tuple(agent_fingerprint(a) for a in agents),
            train_seconds=seconds,
        )

    @classmethod
    def load_or_train(
        cls,
        path: str | os.PathLike[str],
        original: DiffusionQL,
        retain: TrajectoryDataset,
        config: ShadowConfig | None = None,
        *,
        device: str | torch.device | None = "auto",
        progress: ShadowProgress | None = None,
    ) -> ShadowSet:
        """Load the set saved at ``path`` (checked against ``original``/``retain``/``config``), or make and save it.

        A set that exists but was made for something else raises :class:`ShadowMismatchError`; it is never
        silently replaced.
        """
        config = config or ShadowConfig()
        if (Path(path) / _MANIFEST).is_file():
            shadows = cls.load(path, device=device)
            shadows.verify(original, retain, config)
            return shadows
        shadows = cls.train(original, retain, config, progress=progress)
        shadows.save(path)
        return shadows

    # ------------------------------------------------------------------ checking
    @property
    def fingerprint(self) -> str:
        """Identity of the set: SHA-256 of its manifest's identity fields."""
        doc = {
            "source": self.source_fingerprint,
            "dataset": self.dataset_fingerprint,
            "config": self.config.to_dict(),
            "shadows": list(self.shadow_fingerprints),
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode("utf-8")).hexdigest()

    def verify(
        self,
        original: DiffusionQL | None = None,
        retain: TrajectoryDataset | None = None,
        config: ShadowConfig | None = None,
    ) -> None:
        """Raise :class:`ShadowMismatchError` unless the set was made for the given model / dataset / config."""
        problems = []
        if original is not None:
            found = agent_fingerprint(original)
            if found != self.source_fingerprint:
                problems.append(
                    f"model fingerprint {found[:12]}… differs from the one the shadows were made from "
                    f"({self.source_fingerprint[:12]}…)"
                )
        if retain is not None and retain.fingerprint() != self.dataset_fingerprint:
            problems.append(
                f"retain dataset {retain.name!r} (fingerprint {retain.fingerprint()[:12]}…) is not the one the "
                f"shadows were fine-tuned on ({self.dataset_fingerprint[:12]}…)"
            )
        if config is not None and config != self.config:
            problems.append(f"shadow config {config.to_dict()} differs from the set's {self.config.to_dict()}")
        if problems:
            raise ShadowMismatchError("shadow set mismatch: " + "; ".join(problems))

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the set to directory ``path`` (atomically: a temporary sibling renamed into place)."""
        names = [f"shadow_{j:02d}" for j in range(len(self.agents))]
        manifest = {
            "format": SHADOW_SET_FORMAT,
            "source_fingerprint": self.source_fingerprint,
            "dataset_fingerprint": self.dataset_fingerprint,
            "config": self.config.to_dict(),
            "members": names,
            "shadow_fingerprints": list(self.shadow_fingerprints),
            "train_seconds": self.train_seconds,
        }
        return save_agent_set(path, self.agents, names, _MANIFEST, json.dumps(manifest, indent=2, sort_keys=True),
                              overwrite=overwrite, extra={"shadow_set_source": self.source_fingerprint})

    def save_into(self, directory: str | os.PathLike[str]) -> Path:
        """Add the set's files (``shadowset.json``, ``shadow_XX/``) to an existing ``directory`` — a model version's
        reference-set directory, so that one artifact bundle carries both (:meth:`load` reads it back from there).
        Written under a temporary sibling first, so a crash leaves no half-written shadow in ``directory``."""
        target = Path(directory)
        staged = self.save(target.parent / f".{target.name}.shadows", overwrite=True)
        for entry in sorted(staged.iterdir(), key=lambda e: e.name == _MANIFEST):  # the manifest last
            dest = target / entry.name
            if dest.is_dir():
                shutil.rmtree(dest)
            entry.replace(dest)
        staged.rmdir()
        return target

    @staticmethod
    def present(directory: str | os.PathLike[str]) -> bool:
        """Whether ``directory`` holds a saved set (its manifest)."""
        return (Path(directory) / _MANIFEST).is_file()

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, device: str | torch.device | None = "auto") -> ShadowSet:
        """Read a set written by :meth:`save`; every shadow must match its recorded fingerprint."""
        manifest, agents = load_agent_set(
            path, _MANIFEST, SHADOW_SET_FORMAT, names_key="members", fingerprints_key="shadow_fingerprints",
            fingerprint=agent_fingerprint, error=ShadowMismatchError, what="shadow set", device=device)
        return cls(
            agents=tuple(agents),
            config=ShadowConfig(**manifest["config"]),
            source_fingerprint=manifest["source_fingerprint"],
            dataset_fingerprint=manifest["dataset_fingerprint"],
            shadow_fingerprints=tuple(manifest["shadow_fingerprints"]),
            train_seconds=float(manifest["train_seconds"]),
        )
