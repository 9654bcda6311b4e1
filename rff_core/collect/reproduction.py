"""The committed ``reproduction/`` folder: behaviour policies small enough to commit, datasets regenerated from them.

Datasets (≈ 1M transitions) are never committed and SAC training costs about an hour per suite, while every
session runs on a fresh machine. So the repository keeps the two behaviour policies of each collection
(exported by :mod:`rff_core.collect.export`, a few hundred kB each) and a manifest, and a dataset is rolled out
again from them, through the same code the collection pipeline uses (:func:`~rff_core.collect.pipeline.rollout_part`
and :func:`~rff_core.collect.pipeline.assemble_dataset`, with the float64 actor of
:mod:`rff_core.collect.policy64`), on whatever CPU the machine has. Layout::

    reproduction/
      README.md
      MANIFEST.json                       every artifact file (SHA-256, size) and every dataset's content hashes
      policies/<suite>-<profile>/
        medium.safetensors, medium.json   the medium behaviour actor (see rff_core.collect.export)
        expert.safetensors, expert.json   the expert behaviour actor
        collection.json                   suite, seed, kind, the full CollectProfile, SAC steps, the SAC
                                          evaluation history and the medium/expert selection: every input of
                                          the dataset's arrays and metadata

``MANIFEST.json``::

    {"format": "rff-reproduction-manifest", "format_version": 1,
     "files": {"policies/hopper-bench/medium.safetensors": {"sha256": …, "size": …}, …},
     "datasets": {"hopper-bench": {"name", "env_id", "suite", "profile", "kind", "seed", "inference",
                                   "files": [the manifest keys it is made from], "num_trajectories",
                                   "num_transitions", "fingerprint", "content_sha256", "command"}}}

Two hashes name a dataset (:func:`dataset_content_hash`); neither covers ``metadata["wall_s"]``:

* ``fingerprint`` — :meth:`TrajectoryDataset.fingerprint`, the existing hash over the env ID and the ordered
  (trajectory ID, content hash of the six arrays) pairs. It covers exactly the IDs and arrays, so a mismatch
  there means the numbers differ (a CPU-dependent computation, a changed env).
* ``content_sha256`` — SHA-256 of canonical JSON holding the fingerprint, the dataset name, every trajectory's
  labels (task, source, tags, extra: env seed and policy step) and the metadata without ``wall_s``. A mismatch
  here alone means labels or metadata differ.

:func:`regenerate_dataset` checks every file it reads against the manifest before use, and the dataset it
made against both hashes, and raises :class:`ReproductionError` on any difference (a rejected dataset is kept
beside the output as ``dataset.rejected`` for inspection). :func:`export_policies` writes a collection's
policies, records their hashes, regenerates the dataset from the written files and records its hashes; when
the collection directory holds a dataset rolled out by the same inference, it must be equal.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from rff_core.collect.export import actor_from_sb3, file_sha256, load_actor, save_actor
from rff_core.collect.kinds import KINDS
from rff_core.collect.pipeline import assemble_dataset, eval_summary, rollout_part
from rff_core.collect.policy64 import INFERENCE
from rff_core.collect.profiles import CollectProfile
from rff_core.data import TrajectoryDataset
from rff_core.data._atomic import atomic_file
from rff_core.envs import get_suite

__all__ = [
    "MANIFEST_FORMAT",
    "ReproductionError",
    "dataset_content_hash",
    "default_reproduction_dir",
    "export_policies",
    "find_reproduction",
    "load_manifest",
    "regenerate_dataset",
    "verify_file",
]

MANIFEST_NAME = "MANIFEST.json"
MANIFEST_FORMAT = "rff-reproduction-manifest"
_MANIFEST_VERSION = 1
_COLLECTION_FORMAT = "rff-collection-record"
_CONTENT_FORMAT = "rff-dataset-content-v1"
LEVELS = ("medium", "expert")
"""Both policies of a collection are exported, whatever its kind."""


class ReproductionError(ValueError):
    """A committed artifact or a regenerated dataset differs from what the manifest records."""


def default_reproduction_dir() -> Path:
    """``reproduction/`` of the source tree this package runs from, else of the working directory."""
    here = Path(__file__).resolve().parents[2] / "reproduction"
    return here if here.is_dir() else Path.cwd() / "reproduction"


def _canonical_json(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("ascii")


def _write_json(path: Path, data: Any) -> None:
    with atomic_file(path, overwrite=True) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def dataset_content_hash(dataset: TrajectoryDataset) -> dict[str, str]:
    """``{"fingerprint", "content_sha256"}`` of a dataset (module docstring); wall times are not hashed."""
    doc = {
        "format": _CONTENT_FORMAT,
        "name": dataset.name,
        "fingerprint": dataset.fingerprint(),
        "trajectories": [[i.id, i.task, i.source, list(i.tags), dict(i.extra)] for i in dataset.infos],
        "metadata": {k: v for k, v in dataset.metadata.items() if k != "wall_s"},
    }
    return {"fingerprint": dataset.fingerprint(), "content_sha256": hashlib.sha256(_canonical_json(doc)).hexdigest()}


# ---------------------------------------------------------------------------------------------------- manifest
def load_manifest(root: str | Path) -> dict[str, Any]:
    """The manifest of ``root`` (an empty one when the file does not exist yet)."""
    path = Path(root) / MANIFEST_NAME
    if not path.exists():
        return {"format": MANIFEST_FORMAT, "format_version": _MANIFEST_VERSION, "files": {}, "datasets": {}}
    doc = json.loads(path.read_text())
    if doc.get("format") != MANIFEST_FORMAT or doc.get("format_version") != _MANIFEST_VERSION:
        raise ReproductionError(f"{path}: not an {MANIFEST_FORMAT} v{_MANIFEST_VERSION} manifest")
    return doc


def _save_manifest(root: Path, doc: dict[str, Any]) -> None:
    doc["files"] = dict(sorted(doc["files"].items()))
    doc["datasets"] = dict(sorted(doc["datasets"].items()))
    _write_json(root / MANIFEST_NAME, doc)


def _record_file(root: Path, doc: dict[str, Any], path: Path) -> str:
    key = path.resolve().relative_to(root.resolve()).as_posix()
    doc["files"][key] = {"sha256": file_sha256(path), "size": path.stat().st_size}
    return key


def verify_file(root: str | Path, manifest: dict[str, Any], key: str) -> Path:
    """``root/key`` after checking its size and SHA-256 against the manifest; :class:`ReproductionError` if not."""
    path = Path(root) / key
    want = manifest["files"].get(key)
    if want is None:
        raise ReproductionError(f"{key} is not listed in {Path(root) / MANIFEST_NAME}; refusing to use it")
    if not path.is_file():
        raise ReproductionError(f"{path} is listed in the manifest but missing")
    size, digest = path.stat().st_size, file_sha256(path)
    if (size, digest) != (want["size"], want["sha256"]):
        raise ReproductionError(f"{path}: SHA-256 {digest} ({size} bytes) differs from the manifest's "
                                f"{want['sha256']} ({want['size']} bytes); refusing to use a changed policy file")
    return path


# ---------------------------------------------------------------------------------------------------- regenerate
def _policy_keys(key: str, kind: str) -> list[str]:
    folder = f"policies/{key}"
    files = [f"{folder}/collection.json"]
    for level in KINDS[kind]:
        files += [f"{folder}/{level}.json", f"{folder}/{level}.safetensors"]
    return files


def _build(root: Path, manifest: dict[str, Any], key: str) -> tuple[TrajectoryDataset, dict[str, Any]]:
    """Verify the policy files of ``key`` and roll its dataset out from them."""
    collection_key = f"policies/{key}/collection.json"
    collection = json.loads(verify_file(root, manifest, collection_key).read_text())
    if collection.get("format") != _COLLECTION_FORMAT:
        raise ReproductionError(f"{root / collection_key}: not an {_COLLECTION_FORMAT} file")
    suite, kind, seed = collection["suite"], collection["kind"], int(collection["seed"])
    profile = CollectProfile.from_dict(collection["profile"])
    wall: dict[str, float] = {}
    parts = []
    for level in KINDS[kind]:
        verify_file(root, manifest, f"policies/{key}/{level}.safetensors")
        actor = load_actor(verify_file(root, manifest, f"policies/{key}/{level}.json"))
        step = int(collection["selection"][level]["step"])
        if (actor.meta["suite"], actor.meta["level"], actor.meta["policy_step"]) != (suite, level, step):
            raise ReproductionError(f"policies/{key}/{level}.json describes {actor.meta['suite']}/"
                                    f"{actor.meta['level']}@{actor.meta['policy_step']}, not {suite}/{level}@{step}")
        t = time.perf_counter()
        parts.append(rollout_part(actor, suite, level, profile, seed=seed, step=step))
        wall[f"rollout-{level}"] = time.perf_counter() - t
    t = time.perf_counter()
    dataset = assemble_dataset(suite, kind, profile, seed=seed, parts=parts, sac_steps=collection["sac_steps"],
                               sac_evals=collection["sac_evals"], selection=collection["selection"], wall_s={})
    wall["dataset"] = time.perf_counter() - t
    return dataset.with_metadata({**dataset.metadata, "wall_s": wall}), collection


def _check(dataset: TrajectoryDataset, entry: dict[str, Any], where: str) -> None:
    got = dataset_content_hash(dataset)
    if got["fingerprint"] != entry["fingerprint"]:
        raise ReproductionError(
            f"{where}: the regenerated dataset's arrays differ from the committed ones: fingerprint "
            f"{got['fingerprint']} != manifest {entry['fingerprint']} ({dataset.num_transitions} transitions, manifest "
            f"{entry['num_transitions']}). The rollout is not reproducing on this machine (CPU-dependent arithmetic "
            "or a changed env/profile)")
    if got["content_sha256"] != entry["content_sha256"]:
        raise ReproductionError(
            f"{where}: arrays match but labels or metadata differ: content_sha256 {got['content_sha256']} != "
            f"manifest {entry['content_sha256']}")


def find_reproduction(run_args: dict[str, Any], root: str | Path | None = None) -> str | None:
    """The manifest key of committed policies made by exactly this collection, or None.

    ``run_args`` is a collection's ``collect.json`` (suite, seed, kind, the full profile dict). A match needs the
    manifest's dataset entry and a ``collection.json`` (checked against the manifest) with the same four values,
    so a profile changed since the export is never taken for the committed one.
    """
    root = Path(default_reproduction_dir() if root is None else root)
    if not (root / MANIFEST_NAME).exists():
        return None
    manifest = load_manifest(root)
    key = f"{run_args['suite']}-{run_args['profile']['name']}"
    entry = manifest["datasets"].get(key)
    if entry is None or (entry["seed"], entry["kind"]) != (run_args["seed"], run_args["kind"]):
        return None
    collection = json.loads(verify_file(root, manifest, f"policies/{key}/collection.json").read_text())
    wanted = {k: run_args[k] for k in ("suite", "seed", "kind", "profile")}
    return key if {k: collection.get(k) for k in wanted} == wanted else None


def regenerate_dataset(
    suite: str, profile: str, out: str | Path, *, root: str | Path | None = None, verify: bool = True,
) -> TrajectoryDataset:
    """Roll the dataset of ``<suite>-<profile>`` out from the committed policies into ``out/dataset``.

    Every policy file is checked against the manifest before use; with ``verify`` (the default) the dataset
    must match the manifest's hashes, or :class:`ReproductionError` is raised and it is saved as
    ``out/dataset.rejected`` instead. An existing ``out/dataset`` is checked and returned without a rollout.
    ``verify=False`` is for :func:`export_policies`, which records the hashes in the first place.
    """
    root = Path(default_reproduction_dir() if root is None else root)
    manifest = load_manifest(root)
    key = f"{get_suite(suite).name}-{profile}"
    entry = manifest["datasets"].get(key)
    if verify and entry is None:
        known = ", ".join(sorted(manifest["datasets"])) or "none"
        raise ReproductionError(f"{root / MANIFEST_NAME} records no dataset {key!r} (recorded: {known})")
    out = Path(out)
    target = out / "dataset"
    if verify and target.exists():
        existing = TrajectoryDataset.load(target)
        _check(existing, entry, str(target))  # type: ignore[arg-type]
        return existing
    dataset, _ = _build(root, manifest, key)
    if verify:
        try:
            _check(dataset, entry, f"regenerated {key}")  # type: ignore[arg-type]
        except ReproductionError as e:
            rejected = out / "dataset.rejected"
            shutil.rmtree(rejected, ignore_errors=True)
            dataset.save(rejected)
            raise ReproductionError(f"{e} (the rejected dataset is at {rejected})") from e
    dataset.save(target, overwrite=True)
    return dataset


# ---------------------------------------------------------------------------------------------------- export
def export_policies(collect_dir: str | Path, out: str | Path, *, root: str | Path | None = None,
                    dataset_out: str | Path | None = None) -> dict[str, Any]:
    """Export a finished collection's medium and expert policies to ``out`` and record them in the manifest.

    ``root`` (the manifest's folder) defaults to ``out``'s grandparent (``reproduction/policies/<key>`` →
    ``reproduction``). The dataset is then regenerated from the written files (into ``dataset_out``, or a
    temporary directory removed afterwards) and its hashes are recorded. Returns the manifest's dataset entry,
    plus ``"collected"``: how the collection's own dataset compares (equal / absent / not comparable).
    """
    collect_dir, out = Path(collect_dir), Path(out)
    root = Path(out.parent.parent if root is None else root)
    args = json.loads((collect_dir / "collect.json").read_text())
    progress = json.loads((collect_dir / "sac" / "progress.json").read_text())
    selection_path = collect_dir / "selection.json"
    if not progress.get("done") or not selection_path.exists():
        raise ReproductionError(f"{collect_dir}: the SAC stage has not finished (no selection.json yet)")
    selection = json.loads(selection_path.read_text())
    suite, profile = get_suite(args["suite"]).name, CollectProfile.from_dict(args["profile"])
    key = f"{suite}-{profile.name}"
    if out.name != key:
        raise ReproductionError(f"{out}: the policies of {key!r} go in a folder named {key!r}")
    evals = json.loads((collect_dir / "sac" / "evals.json").read_text())

    manifest = load_manifest(root)
    out.mkdir(parents=True, exist_ok=True)
    for level in LEVELS:
        step = int(selection[level]["step"])
        checkpoint = collect_dir / "sac" / "policies" / f"step_{step:08d}.zip"
        actor = actor_from_sb3(checkpoint, suite, level=level, policy_step=step,
                               source=checkpoint.relative_to(collect_dir).as_posix())
        for path in save_actor(actor, out, level):
            _record_file(root, manifest, path)
    collection = {
        "format": _COLLECTION_FORMAT, "format_version": 1, "suite": suite, "kind": args["kind"],
        "seed": int(args["seed"]), "profile": profile.to_dict(), "sac_steps": int(progress["num_timesteps"]),
        "sac_evals": eval_summary(evals), "selection": selection, "source_collect_dir": str(collect_dir),
    }
    _write_json(out / "collection.json", collection)
    _record_file(root, manifest, out / "collection.json")
    _save_manifest(root, manifest)

    with tempfile.TemporaryDirectory(prefix="rff-export-") as tmp:
        work = Path(tmp) if dataset_out is None else Path(dataset_out)
        dataset = regenerate_dataset(suite, profile.name, work, root=root, verify=False)
    hashes = dataset_content_hash(dataset)
    entry = {
        "name": dataset.name, "env_id": dataset.env_id, "suite": suite, "profile": profile.name,
        "kind": args["kind"], "seed": int(args["seed"]), "inference": INFERENCE,
        "files": _policy_keys(key, args["kind"]), "num_trajectories": dataset.num_trajectories,
        "num_transitions": dataset.num_transitions, **hashes,
        "command": f"rff data regenerate --suite {suite} --profile {profile.name} --out DIR",
    }
    collected_path = collect_dir / "dataset"
    if not collected_path.exists():
        collected = "absent"
    else:
        collected_ds = TrajectoryDataset.load(collected_path)
        if collected_ds.metadata.get("rollout_inference") != INFERENCE:
            collected = "not comparable: rolled out before the float64 export (torch float32 inference)"
        else:
            _check(collected_ds, entry, f"{collected_path} (the collection's own dataset)")
            collected = "equal"
    manifest = load_manifest(root)
    manifest["datasets"][key] = entry
    _save_manifest(root, manifest)
    return {**entry, "collected": collected}
