"""Datasets, trajectories and model versions as the SQL log knows them: registration, membership, lineage, purge.

**One line per dataset, shared by all its models.** Uploads create version 1; every later version is derived
from the dataset's *newest* version (:func:`derive_dataset_version`), never from the version a model was trained
on, so a dataset's versions form one line ``1 ⊇ 2 ⊇ … ⊇ n`` (each drops trajectories, none adds any). On a line,
membership is a number comparison: trajectory ``t`` is in version ``V`` iff ``added_in(t).version ≤ V.version``
and (``t`` never left the line or ``deleted_in(t).version > V.version``) — :func:`is_member`. Model versions
form a line per model (parent → child), each pointing at the line version whose content it was trained on.

**A per-model forget.** A request that names one model takes the trajectory out of the dataset's line: the job
writes ``newest − forget`` as the next version and moves its model there. Every *other* model whose current
version points at an older line version still holds the trajectory, and membership says so (its version number
is below ``deleted_in``): a request for the ID on such a model is accepted, "forget everywhere" fans out to it,
and the trajectory's raw data stays until the last such model lets go of it. The next unlearning job on such a
model *catches up*: since its new version must sit on the line's newest version, it also unlearns every
trajectory its old version holds that has left the line since (:func:`left_line`), and its certificate lists
those keyed hashes apart from the request's own. A job that finds the line moved under it while it computed
(another model's job dropped a trajectory this model still holds) writes nothing and is requeued
(:class:`LineMoved`). Versions forked by older releases (two models deriving from their own bases) are repaired
by ``rff-service repair-lineage`` (:mod:`service.lineage_repair`).

Purging (:func:`purge_trajectories`) happens once no consumer needs the old data any more. When an unlearning job
finishes, the forgotten trajectories leave the dataset's line (``deleted_in`` = the new version) at once. Their raw
data — the bundles of the older dataset versions and the trajectory rows' raw IDs — is removed as soon as no
*consumer* still needs an older version that holds them, a consumer being the newest version of some model or an
unfinished job (but a purge job, which needs nothing kept: :mod:`service.erasure.purge`). "Forget me everywhere"
over two models trained on the same data thus purges when the second model's job finishes, not the first (the
second still needs the forget set to unlearn it). A model nobody asked to unlearn keeps its training data alive,
and the rows say so (live, with ``deleted_in`` set). Purged rows keep only the keyed hash. Ancestor model versions
whose weights were trained on the data are emptied too. The blobs to delete are *returned*: the caller removes them
from the store only after its transaction commits, so a crash never leaves the database pointing at missing files;
blobs left behind by a crash or a failed write are collected by :func:`collect_garbage` (the sweeper runs it).

A derived version with the same content as the newest (the second model's job of "forget everywhere", whose
trajectories the first job already dropped) is not duplicated: the job lands on the newest version.

This module never imports torch: checkpoints are validated from their safetensors headers and ``state.json``.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import lzma
import os
import shutil
import struct
import tarfile
import tempfile
import threading
import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Select, bindparam, func, select, text
from sqlalchemy.orm import Session

from rff_core.data import TrajectoryDataset
from rff_core.data.decoded_size import enforce_limit
from rff_core.data.errors import DatasetError, DecodedSizeError
from service.audit_log import append_event
from service.bulk import in_list
from service.db import on_postgresql
from service.models import (
    AliasMove,
    BlobDeletion,
    Dataset,
    DatasetVersion,
    DeletionRequestTrajectory,
    Job,
    Model,
    ModelAlias,
    ModelVersion,
    Trajectory,
    TrajectoryStatus,
    VersionStatus,
    utcnow,
)
from service.security import trajectory_key
from service.settings import Settings
from service.storage import ArtifactStore

__all__ = [
    "CHECKPOINT_FILES",
    "DATASET_FORMATS",
    "DEFAULT_ALIAS",
    "UNKNOWN_ENV_ID",
    "DatasetImportError",
    "DecodedTooLargeError",
    "LineMoved",
    "LineageError",
    "Resolution",
    "UploadEnvError",
    "archive_sizes",
    "collect_garbage",
    "current_versions_holding",
    "current_versions_holding_rows",
    "current_versions_holding_rows_many",
    "dataset_version_members",
    "derive_dataset_version",
    "discard_model_version",
    "drain_blob_deletions",
    "extract_archive",
    "forget_ids_for_job",
    "held_model_version",
    "holdout_ids_for_version",
    "import_dataset_file",
    "is_member",
    "known_env_ids",
    "left_line",
    "materialize_dataset_version",
    "materialize_model_version",
    "move_alias",
    "needed_dataset_versions",
    "newest_dataset_version",
    "newest_model_version",
    "newest_versions_subquery",
    "purge_trajectories",
    "referenced_blobs",
    "register_dataset_version",
    "register_model_version",
    "register_uploaded_checkpoint",
    "release_model_version",
    "resolve_trajectories",
    "resolve_trajectories_many",
    "schedule_blob_deletions",
    "settle_env_id",
    "validate_checkpoint_dir",
    "version_numbers",
]

DATASET_FORMATS = ("native", "minari", "hdf5", "npz")
DEFAULT_ALIAS = "production"
CHECKPOINT_FILES = ("weights.safetensors", "training.safetensors", "state.json")
_CHECKPOINT_FORMAT = "rff-diffusion-ql/1"
_MAX_ARCHIVE_MEMBERS = 64
_SAFETENSORS_HEADER_MAX = 100 * 1024 * 1024
_minari_lock = threading.Lock()


class LineageError(ValueError):
    """A request the lineage cannot honour (wrong dataset, malformed checkpoint, …); the message says why."""


class LineMoved(LineageError):
    """The dataset's line dropped trajectories this run's model still holds while it computed: its result cannot
    sit on the newest version; the run is to be redone from the current line (the worker requeues it)."""


class DatasetImportError(LineageError):
    """An uploaded dataset that cannot be read in the declared format."""


class DecodedTooLargeError(DatasetImportError):
    """An upload whose arrays would decode to more than the limit (found from its headers, nothing read)."""

    def __init__(self, exc: DecodedSizeError) -> None:
        super().__init__(str(exc))
        self.decoded_bytes = exc.decoded_bytes
        self.limit_bytes = exc.limit_bytes
        self.complete = exc.complete
        self.largest = exc.largest


class UploadEnvError(DatasetImportError):
    """The upload's environment is missing, unknown, or contradicts the ``env_id`` given with it.

    ``slug`` is the problem type (``environment-required``, ``unknown-environment``, ``environment-mismatch``),
    ``file_env_id`` what the file names (None: nothing), ``valid`` the accepted values."""

    def __init__(self, message: str, *, slug: str, file_env_id: str | None, valid: Sequence[str]) -> None:
        super().__init__(message)
        self.slug = slug
        self.file_env_id = file_env_id
        self.valid = list(valid)


UNKNOWN_ENV_ID = "unknown"
"""What the readers put where a file names no environment (plain NPZ, D4RL HDF5, Minari without an env spec)."""


# ------------------------------------------------------------------------------------------------ archives
def extract_archive(archive: Path, dest: Path, *, max_bytes: int) -> Path:
    """Safely unpack a .zip or .tar(.gz) into ``dest``: regular files only, no absolute paths, no ``..``, at most
    ``max_bytes`` unpacked. Returns the directory holding the files (a single top-level folder is descended)."""
    dest.mkdir(parents=True, exist_ok=True)
    total = 0

    def check(name: str, size: int) -> Path:
        nonlocal total
        total += size
        if total > max_bytes:
            raise LineageError(f"the archive unpacks to more than {max_bytes} bytes")
        parts = Path(name).parts
        if not name or Path(name).is_absolute() or ".." in parts:
            raise LineageError(f"the archive holds an unsafe path: {name!r}")
        target = (dest / name).resolve()
        if not target.is_relative_to(dest.resolve()):
            raise LineageError(f"the archive holds an unsafe path: {name!r}")
        return target

    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            infos = [i for i in zf.infolist() if not i.is_dir()]
            if len(infos) > _MAX_ARCHIVE_MEMBERS * 64:
                raise LineageError("the archive holds too many files")
            for info in infos:
                target = check(info.filename, info.file_size)
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out)
    else:
        try:
            tf = tarfile.open(archive)  # noqa: SIM115 (opened apart so a bad file gets our error; closed below)
        except tarfile.TarError as exc:
            raise LineageError("the upload is neither a zip nor a tar archive") from exc
        with tf:
            for member in tf.getmembers():
                if member.isdir():
                    continue
                if not member.isfile():
                    raise LineageError(f"the archive holds a link or special file: {member.name!r}")
                target = check(member.name, member.size)
                target.parent.mkdir(parents=True, exist_ok=True)
                src = tf.extractfile(member)
                assert src is not None  # a regular file always has a stream
                with src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out)
    entries = [p for p in dest.iterdir() if not p.name.startswith(("__MACOSX", "."))]
    if len(entries) == 1 and entries[0].is_dir():
        return entries[0]
    return dest


# ------------------------------------------------------------------------------------------------ datasets
def archive_sizes(archive: Path, limit: int) -> tuple[dict[str, int], bool]:
    """Uncompressed size of each regular file in the .zip or .tar(.gz) ``archive``, from its headers (nothing is
    unpacked), and whether the listing is complete: a tar is read lazily and stops at the first member that takes
    the total past ``limit`` (its headers are spread through the stream)."""
    sizes: dict[str, int] = {}
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            return {i.filename: i.file_size for i in zf.infolist() if not i.is_dir()}, True
    try:
        with tarfile.open(archive) as tf:
            total = 0
            for member in tf:
                if member.isfile():
                    sizes[member.name] = member.size
                    total += member.size
                    if total > limit:
                        return sizes, False
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise LineageError("the upload is neither a zip nor a tar archive") from exc
    return sizes, True


def import_dataset_file(path: Path, fmt: str, name: str, *, max_bytes: int = 1 << 34,
                        max_decoded_bytes: int | None = None, env_id: str | None = None) -> TrajectoryDataset:
    """Read an uploaded file: ``native`` / ``minari`` (a .zip or .tar of the directory), ``hdf5`` (D4RL-style),
    ``npz``. Archives unpack to at most ``max_bytes``; the arrays must decode to at most ``max_decoded_bytes``,
    which is checked from the file's headers before any array is read (:class:`DecodedTooLargeError`; a native
    dataset is read whole, so its archive's member sizes are its decoded size). The environment is then settled
    with ``env_id`` (:func:`settle_env_id`). Raises :class:`DatasetImportError` with the reason."""
    if fmt not in DATASET_FORMATS:
        raise DatasetImportError(f"unknown dataset format {fmt!r}; expected one of {', '.join(DATASET_FORMATS)}")
    try:
        if fmt == "npz":
            from rff_core.data.formats import from_npz

            data = from_npz(path, name=name, max_decoded_bytes=max_decoded_bytes)
        elif fmt == "hdf5":
            from rff_core.data.formats import from_d4rl_hdf5

            data = from_d4rl_hdf5(path, name=name, max_decoded_bytes=max_decoded_bytes)
        else:
            if fmt == "native" and max_decoded_bytes is not None:
                sizes, complete = archive_sizes(path, max_decoded_bytes)
                if sizes:
                    enforce_limit("the native dataset", sizes, max_decoded_bytes, complete=complete)
            with tempfile.TemporaryDirectory() as tmp:
                root = extract_archive(path, Path(tmp) / "x", max_bytes=max_bytes)
                if fmt == "native":
                    data = TrajectoryDataset.load(root).with_name(name)
                else:
                    data = _import_minari(root, name, max_decoded_bytes)
    except DecodedSizeError as exc:
        raise DecodedTooLargeError(exc) from exc
    except LineageError as exc:
        raise DatasetImportError(str(exc)) from exc
    except (DatasetError, OSError, KeyError, ValueError, TypeError, EOFError, NotImplementedError, RuntimeError,
            zipfile.BadZipFile, zlib.error, lzma.LZMAError, struct.error, tokenize.TokenError) as exc:
        # A corrupt file fails in its container's own way: zipfile (an .npz is a zip; a mangled header names a
        # compression it does not implement, or an encrypted member: RuntimeError), zlib / lzma (its members are
        # compressed), a truncated stream (EOFError, struct), a mangled .npy header (numpy tokenizes it).
        raise DatasetImportError(f"cannot read the upload as {fmt}: {exc}") from exc
    return settle_env_id(data, env_id)


def known_env_ids() -> tuple[str, ...]:
    """Every value an upload's ``env_id`` may take: the task suites' short names, then their gym ids."""
    from rff_core.envs.registry import SUITES

    return (*SUITES, *(s.gym_id for s in SUITES.values()))


def _suite_gym_id(env_id: str) -> str | None:
    from rff_core.envs.registry import get_suite

    try:
        return get_suite(env_id).gym_id
    except ValueError:
        return None


def settle_env_id(data: TrajectoryDataset, env_id: str | None) -> TrajectoryDataset:
    """``data`` with the environment it will be trained on, from the file or ``env_id`` (a suite's short name or
    gym id), refusing (:class:`UploadEnvError`) what training would fail on later:

    * ``env_id`` not a known suite → ``unknown-environment``;
    * the file names no environment (every D4RL file) and no ``env_id`` → ``environment-required``;
    * the file names one that is not a known suite → ``unknown-environment``;
    * the file names one and ``env_id`` another suite → ``environment-mismatch`` (a conflict is refused, never
      settled by either side winning: one of them is wrong about the data).

    A file without an environment gets the suite's gym id; a file naming one keeps its own spelling (its stored
    fingerprint covers it)."""
    valid = known_env_ids()
    listed = ", ".join(valid)
    requested = None
    if env_id is not None:
        requested = _suite_gym_id(env_id)
        if requested is None:
            raise UploadEnvError(f"env_id {env_id!r} is not a known environment; valid values: {listed}.",
                                 slug="unknown-environment", file_env_id=None, valid=valid)
    named = data.env_id if data.env_id != UNKNOWN_ENV_ID else None
    if named is None:
        if requested is None:
            raise UploadEnvError(
                "The file names no environment (D4RL files never do). Name it with the form field env_id, e.g. "
                f"-F env_id=halfcheetah; valid values: {listed}.",
                slug="environment-required", file_env_id=None, valid=valid)
        return data.with_env_id(requested)
    file_suite = _suite_gym_id(named)
    if requested is not None and requested != file_suite:
        raise UploadEnvError(
            f"The file names environment {named!r} but the form field env_id says {env_id!r}; they must agree "
            "(leave env_id out to use the file's).", slug="environment-mismatch", file_env_id=named, valid=valid)
    if file_suite is None:
        raise UploadEnvError(f"The file names environment {named!r}, which is not a known environment; valid "
                             f"values: {listed}.", slug="unknown-environment", file_env_id=named, valid=valid)
    return data


def _import_minari(root: Path, name: str, max_decoded_bytes: int | None = None) -> TrajectoryDataset:
    from rff_core.data.formats import from_minari

    # Minari finds datasets through MINARI_DATASETS_PATH/<id>/data; lay the upload out that way, under a lock
    # because the variable is process-wide.
    with tempfile.TemporaryDirectory() as tmp, _minari_lock:
        dataset_id = "upload/uploaded-v0"
        target = Path(tmp) / dataset_id
        target.parent.mkdir(parents=True)
        shutil.copytree(root, target)
        if not (target / "data").is_dir():
            raise DatasetImportError("a Minari upload must hold the dataset directory (with its data/ folder)")
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = tmp
        try:
            return from_minari(dataset_id, name=name, max_decoded_bytes=max_decoded_bytes)
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def _save_native(data: TrajectoryDataset, tmp: Path) -> Path:
    return data.save(tmp / "dataset")


def register_dataset_version(
    session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, dataset: Dataset,
    data: TrajectoryDataset | Path, source_format: str, parent: DatasetVersion | None, job_id: str | None,
    actor: str, written: set[str] | None = None,
) -> DatasetVersion:
    """Store ``data`` as the next version of ``dataset``. Version 1 creates the trajectory rows; a child version
    extends the line: ``parent`` must be the dataset's newest version and ``data`` a subset of its members (the
    removed ones are purged by the caller). Content equal to the parent's is the parent (nothing new). The digests
    of the blobs stored are added to ``written`` (for the caller's clean-up if its transaction fails)."""
    loaded = TrajectoryDataset.load(data) if isinstance(data, Path) else data
    if parent is not None and parent.dataset_id != dataset.id:
        raise LineageError("the parent version belongs to another dataset")
    if parent is not None:
        newest = newest_dataset_version(session, dataset.id)
        if newest is None or newest.id != parent.id:
            raise LineageError(f"a derived dataset version extends the line's newest version "
                               f"({getattr(newest, 'version', None)}), not version {parent.version}")
        if parent.fingerprint == loaded.fingerprint() and parent.bundle is not None:
            return parent
    with tempfile.TemporaryDirectory(dir=store.root / "tmp") as tmp:
        native_dir = data if isinstance(data, Path) else _save_native(data, Path(tmp))
        bundle = store.put_bundle(native_dir)
    if written is not None:
        written.update(bundle.values())
    number = (session.execute(select(func.max(DatasetVersion.version)).where(
        DatasetVersion.dataset_id == dataset.id)).scalar_one_or_none() or 0) + 1
    version = DatasetVersion(tenant_id=tenant_id, dataset_id=dataset.id, version=number,
                             parent_version_id=None if parent is None else parent.id, source_format=source_format,
                             bundle=bundle, fingerprint=loaded.fingerprint(), env_id=loaded.env_id,
                             num_trajectories=loaded.num_trajectories, num_transitions=loaded.num_transitions,
                             created_by_job_id=job_id)
    session.add(version)
    session.flush()
    hashes = loaded.content_hashes()
    if parent is None:
        if number != 1:
            raise LineageError("only the first version of a dataset may add trajectories")
        for position, info in enumerate(loaded.infos):
            session.add(Trajectory(tenant_id=tenant_id, dataset_id=dataset.id,
                                   id_key=trajectory_key(settings.secret_key, dataset.id, info.id),
                                   external_id=info.id, position=position, content_sha256=hashes[info.id],
                                   task=info.task, length=int(info.length), added_in_version_id=version.id))
        session.flush()
        if on_postgresql(session):
            # Fresh statistics for the planner: until autovacuum gets to it (a minute or more), the table looks as
            # small as it was, and the intake's keyed-hash lookup ran as a scan of the tenant's every row. Its lock,
            # held to the commit, only holds up another ANALYZE or VACUUM of the table (a concurrent upload's).
            session.execute(text("ANALYZE trajectories"))
    else:
        live = {t.external_id: t for t in dataset_version_members(session, parent) if t.external_id is not None}
        extra = [i for i in loaded.ids if i not in live]
        if extra:
            raise LineageError(f"a derived dataset version may only drop trajectories; new: {extra[:10]}")
        changed = [i for i in loaded.ids if live[i].content_sha256 != hashes[i]]
        if changed:
            raise LineageError(f"trajectories changed content in a derived version: {changed[:10]}")
    session.flush()
    append_event(session, tenant_id=tenant_id, event_type="dataset.version_created", actor=actor, job_id=job_id,
                 payload={"dataset_id": dataset.id, "dataset_version_id": version.id, "version": number,
                          "parent_version_id": version.parent_version_id, "fingerprint": version.fingerprint,
                          "num_trajectories": version.num_trajectories, "num_transitions": version.num_transitions,
                          "bundle": bundle})
    return version


def newest_dataset_version(session: Session, dataset_id: str, *, lock: bool = False) -> DatasetVersion | None:
    """The head of the dataset's line; with ``lock``, the dataset row is locked first (``FOR UPDATE``), so the
    caller is the only one extending the line until it commits."""
    if lock:
        session.execute(select(Dataset.id).where(Dataset.id == dataset_id).with_for_update())
    return session.execute(select(DatasetVersion).where(DatasetVersion.dataset_id == dataset_id).order_by(
        DatasetVersion.version.desc()).limit(1)).scalar_one_or_none()


def left_line(session: Session, version: DatasetVersion) -> list[Trajectory]:
    """Live rows that ``version`` holds and the line's newest version no longer does: what a model on ``version``
    must also unlearn to move to the newest version (the module docstring's catch-up), in dataset order."""
    newest = newest_dataset_version(session, version.dataset_id)
    if newest is None or newest.id == version.id:
        return []
    numbers = version_numbers(session, version.dataset_id)
    rows = session.execute(select(Trajectory).where(
        Trajectory.dataset_id == version.dataset_id, Trajectory.status == TrajectoryStatus.ACTIVE,
        Trajectory.deleted_in_version_id.is_not(None)).order_by(Trajectory.position)).scalars()
    return [t for t in rows if is_member(t, version, numbers) and not is_member(t, newest, numbers)]


def derive_dataset_version(
    session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, dataset: Dataset,
    base: DatasetVersion, retained: Path | None, forget_ids: Sequence[str], job_id: str | None, actor: str,
    written: set[str] | None = None,
) -> DatasetVersion:
    """The line's next version after an unlearning run on ``base`` that forgot ``forget_ids`` (``retained``:
    ``base`` without them, as the run wrote it): ``newest − forget_ids``, under the dataset row's lock.

    When ``base`` is the newest version, ``retained`` is that content. Otherwise (or when ``retained`` is None:
    an accepted held run, whose files are gone) the newest version's data is read and the forgotten trajectories
    dropped from it; if the line dropped a trajectory that ``base`` holds
    and the run did not forget (another model's job, while this one computed), the model's new weights would
    still hold it under a version that says otherwise: :class:`LineMoved`."""
    newest = newest_dataset_version(session, dataset.id, lock=True)
    assert newest is not None  # base is one of its versions
    if newest.id == base.id and retained is not None:
        return register_dataset_version(session, store, settings, tenant_id=tenant_id, dataset=dataset,
                                        data=retained, source_format="native", parent=newest, job_id=job_id,
                                        actor=actor, written=written)
    forget = set(forget_ids)
    moved = [t for t in left_line(session, base) if t.external_id not in forget]
    if moved:
        raise LineMoved(f"dataset {dataset.id} moved to version {newest.version} while the run computed on "
                        f"version {base.version}: {len(moved)} trajectories it holds left the line meanwhile")
    with materialize_dataset_version(store, newest) as directory:
        current = TrajectoryDataset.load(directory)
        drop = [i for i in current.ids if i in forget]
        data = current.without(drop) if drop else current
        return register_dataset_version(session, store, settings, tenant_id=tenant_id, dataset=dataset, data=data,
                                        source_format="native", parent=newest, job_id=job_id, actor=actor,
                                        written=written)


def is_member(trajectory: Trajectory, version: DatasetVersion, versions: dict[str, int]) -> bool:
    """Membership rule of the module docstring; ``versions`` maps dataset-version ids to their numbers."""
    return _holds(trajectory, version.dataset_id, version.version, versions)


def _holds(trajectory: Trajectory, dataset_id: str, number: int, versions: dict[str, int]) -> bool:
    """:func:`is_member` for version ``number`` of ``dataset_id``, without a loaded DatasetVersion row."""
    if trajectory.dataset_id != dataset_id:
        return False
    if versions[trajectory.added_in_version_id] > number:
        return False
    return trajectory.deleted_in_version_id is None or versions[trajectory.deleted_in_version_id] > number


def version_numbers(session: Session, dataset_id: str) -> dict[str, int]:
    """``{dataset-version id: version number}`` of one dataset: the map :func:`is_member` reads."""
    rows = session.execute(select(DatasetVersion.id, DatasetVersion.version).where(
        DatasetVersion.dataset_id == dataset_id)).all()
    return {row[0]: row[1] for row in rows}


def dataset_version_members(session: Session, version: DatasetVersion) -> list[Trajectory]:
    """The trajectory rows of ``version``, in dataset order."""
    numbers = version_numbers(session, version.dataset_id)
    rows = session.execute(select(Trajectory).where(Trajectory.dataset_id == version.dataset_id).order_by(
        Trajectory.position)).scalars()
    return [t for t in rows if is_member(t, version, numbers)]


@contextlib.contextmanager
def materialize_dataset_version(store: ArtifactStore, version: DatasetVersion) -> Iterator[Path]:
    """A temporary native-format directory of ``version`` (verified blobs); removed on exit."""
    if version.bundle is None:
        raise LineageError(f"dataset version {version.id} was purged; its data no longer exists")
    with tempfile.TemporaryDirectory(dir=store.root / "tmp") as tmp:
        yield store.materialize(version.bundle, Path(tmp) / "dataset")


# -------------------------------------------------------------------------------------------- trajectories
@dataclass
class Resolution:
    """Trajectory IDs of a request, looked up in the tenant's datasets."""

    found: list[Trajectory] = field(default_factory=list)
    """Live rows (one per dataset holding the ID)."""
    unknown: list[str] = field(default_factory=list)
    """IDs no dataset of the tenant has ever held."""
    deleted: list[Trajectory] = field(default_factory=list)
    """Rows of IDs that are held only as deleted (already erased)."""
    deleted_ids: list[str] = field(default_factory=list)


def resolve_trajectories(session: Session, settings: Settings, *, tenant_id: str, ids: Sequence[str],
                         dataset_id: str | None = None) -> Resolution:
    """Find each ID by its keyed hash in the tenant's datasets (optionally one dataset)."""
    return resolve_trajectories_many(session, settings, tenant_id=tenant_id, id_lists=[ids], dataset_id=dataset_id)[0]


# The intake's lookups run once per batch, and building a statement (and its cache key) cost SQLAlchemy more than
# running it: each is built once, with bound parameters, and reused (SQLAlchemy memoises a statement's cache key).
@functools.cache
def _tenant_datasets(by_dataset: bool) -> Select[Any]:
    query = select(Dataset.id).where(Dataset.tenant_id == bindparam("tenant_id"))
    return query.where(Dataset.id == bindparam("dataset_id")) if by_dataset else query


@functools.cache
def _rows_by_key(postgresql: bool) -> Select[Any]:
    return select(Trajectory).where(Trajectory.tenant_id == bindparam("tenant_id"),
                                    in_list(Trajectory.id_key, "keys", postgresql=postgresql))


def newest_versions_subquery() -> Any:
    """``(model_id, v)``: each model's newest ``ready`` version number — its current version. A ``held`` version
    (awaiting an operator's decision) or a ``discarded`` one is never a model's current version."""
    return (select(ModelVersion.model_id, func.max(ModelVersion.version).label("v"))
            .where(ModelVersion.status == VersionStatus.READY).group_by(ModelVersion.model_id).subquery())


@functools.cache
def _holding_query(by_model: bool, postgresql: bool) -> Select[Any]:
    """Every version of the datasets ``:dataset_ids``, each outer-joined with the newest version of the tenant's
    models (``:tenant_id``; with ``by_model``, of ``:model_id`` only) trained on it."""
    newest = newest_versions_subquery()
    current = (select(ModelVersion.id).join(newest, (ModelVersion.model_id == newest.c.model_id)
                                            & (ModelVersion.version == newest.c.v))
               .join(Model, Model.id == ModelVersion.model_id).where(Model.tenant_id == bindparam("tenant_id")))
    if by_model:
        current = current.where(Model.id == bindparam("model_id"))
    return (select(DatasetVersion.id, DatasetVersion.dataset_id, DatasetVersion.version, ModelVersion,
                   Model.created_at)
            .select_from(DatasetVersion)
            .outerjoin(ModelVersion, (ModelVersion.dataset_version_id == DatasetVersion.id)
                       & ModelVersion.id.in_(current.scalar_subquery()))
            .outerjoin(Model, Model.id == ModelVersion.model_id)
            .where(in_list(DatasetVersion.dataset_id, "dataset_ids", postgresql=postgresql)))


def resolve_trajectories_many(session: Session, settings: Settings, *, tenant_id: str,
                              id_lists: Sequence[Sequence[str]], dataset_id: str | None = None) -> list[Resolution]:
    """:func:`resolve_trajectories` for several requests of one tenant at once: the same two queries (the tenant's
    datasets, the rows of every keyed hash) whatever their number; one :class:`Resolution` per ID list."""
    dataset_ids = list(session.execute(_tenant_datasets(dataset_id is not None),
                                       {"tenant_id": tenant_id, "dataset_id": dataset_id}).scalars())
    key_to_id: dict[str, str] = {}
    for traj_id in dict.fromkeys(i for ids in id_lists for i in ids):
        for ds in dataset_ids:
            key_to_id[trajectory_key(settings.secret_key, ds, traj_id)] = traj_id
    rows: list[Trajectory] = []
    keys = list(key_to_id)
    by_key = _rows_by_key(on_postgresql(session))
    for start in range(0, len(keys), 1000):
        rows += session.execute(by_key, {"tenant_id": tenant_id, "keys": keys[start:start + 1000]}).scalars()
    live: dict[str, list[Trajectory]] = {}
    gone: dict[str, list[Trajectory]] = {}
    for row in rows:
        target = live if row.status == TrajectoryStatus.ACTIVE else gone
        target.setdefault(key_to_id[row.id_key], []).append(row)
    out = []
    for ids in id_lists:
        resolution = Resolution()
        for traj_id in dict.fromkeys(ids):
            if traj_id in live:
                resolution.found += live[traj_id]
            elif traj_id in gone:
                resolution.deleted += gone[traj_id]
                resolution.deleted_ids.append(traj_id)
            else:
                resolution.unknown.append(traj_id)
        out.append(resolution)
    return out


# ------------------------------------------------------------------------------------------------- models
def newest_model_version(session: Session, model_id: str) -> ModelVersion | None:
    """The model's current version: its newest ``ready`` one (held and discarded versions are not on its line)."""
    return session.execute(select(ModelVersion).where(
        ModelVersion.model_id == model_id, ModelVersion.status == VersionStatus.READY).order_by(
        ModelVersion.version.desc()).limit(1)).scalar_one_or_none()


def held_model_version(session: Session, model_id: str) -> ModelVersion | None:
    """The model's version awaiting an operator's decision, if any (at most one: the model's jobs wait while it
    exists, so no second run can produce another)."""
    return session.execute(select(ModelVersion).where(
        ModelVersion.model_id == model_id, ModelVersion.status == VersionStatus.HELD).order_by(
        ModelVersion.version.desc()).limit(1)).scalar_one_or_none()


def current_versions_holding(session: Session, *, tenant_id: str, trajectories: Iterable[Trajectory],
                             model_id: str | None = None) -> list[ModelVersion]:
    """The newest version of each of the tenant's models (or of ``model_id``) whose dataset version holds any of
    ``trajectories``."""
    return [v for v, _ in current_versions_holding_rows(session, tenant_id=tenant_id, trajectories=trajectories,
                                                        model_id=model_id)]


def current_versions_holding_rows_many(session: Session, *, tenant_id: str,
                                       trajectory_lists: Sequence[Sequence[Trajectory]], model_id: str | None = None
                                       ) -> list[list[tuple[ModelVersion, list[Trajectory]]]]:
    """:func:`current_versions_holding_rows` for several requests of one tenant in one query: it runs on the union
    of their rows, and each request gets the versions holding any of its own rows, with only those rows."""
    union = list({t.id: t for ts in trajectory_lists for t in ts}.values())
    rows = current_versions_holding_rows(session, tenant_id=tenant_id, trajectories=union, model_id=model_id)
    held_ids = [(v, {t.id for t in rows_held}) for v, rows_held in rows]  # once: a batch has many requests
    out = []
    for ts in trajectory_lists:
        mine = [(v, [t for t in ts if t.id in ids]) for v, ids in held_ids]
        out.append([(v, h) for v, h in mine if h])
    return out


def current_versions_holding_rows(session: Session, *, tenant_id: str, trajectories: Iterable[Trajectory],
                                  model_id: str | None = None) -> list[tuple[ModelVersion, list[Trajectory]]]:
    """:func:`current_versions_holding`, each version with the rows of ``trajectories`` its dataset version holds.

    One query (instead of three per model): every version of the trajectories' datasets, each outer-joined with
    the newest version of the tenant's models trained on it; membership is then checked in Python with
    :func:`is_member`'s rule, on the rows as the caller holds them.
    """
    by_dataset: dict[str, list[Trajectory]] = {}
    for t in trajectories:
        by_dataset.setdefault(t.dataset_id, []).append(t)
    if not by_dataset:
        return []
    rows = session.execute(_holding_query(model_id is not None, on_postgresql(session)),
                           {"tenant_id": tenant_id, "model_id": model_id, "dataset_ids": list(by_dataset)}).all()
    numbers: dict[str, dict[str, int]] = {}
    for dv_id, ds_id, number, _, _ in rows:
        numbers.setdefault(ds_id, {})[dv_id] = number
    found = []
    for _, ds_id, number, version, created_at in rows:
        if version is None:
            continue
        held = [t for t in by_dataset[ds_id] if _holds(t, ds_id, number, numbers[ds_id])]
        if held:
            found.append((created_at, version.model_id, version, held))
    found.sort(key=lambda f: (f[0], f[1]))  # the models' creation order, as before
    return [(version, held) for _, _, version, held in found]


def validate_checkpoint_dir(directory: Path) -> dict[str, Any]:
    """Check a checkpoint without torch: the three files, their SHA-256 against ``state.json``, the safetensors
    headers. Returns the parsed ``state.json``."""
    import hashlib

    missing = [n for n in CHECKPOINT_FILES if not (directory / n).is_file()]
    if missing:
        raise LineageError(f"the checkpoint lacks {', '.join(missing)} (expected {', '.join(CHECKPOINT_FILES)})")
    unexpected = sorted(p.name for p in directory.iterdir() if p.name not in CHECKPOINT_FILES)
    if unexpected:
        raise LineageError(f"the checkpoint holds unexpected files: {', '.join(unexpected)}")
    try:
        state = json.loads((directory / "state.json").read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LineageError(f"state.json is not valid JSON: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
        raise LineageError(f"state.json is not an {_CHECKPOINT_FORMAT} checkpoint")
    for key in ("config", "sha256", "step"):
        if key not in state:
            raise LineageError(f"state.json lacks {key!r}")
    for name in ("weights.safetensors", "training.safetensors"):
        data = (directory / name).read_bytes()
        if len(data) < 8:
            raise LineageError(f"{name} is not a safetensors file")
        (header_len,) = struct.unpack("<Q", data[:8])
        if header_len > min(_SAFETENSORS_HEADER_MAX, len(data) - 8):
            raise LineageError(f"{name} has an invalid safetensors header")
        try:
            header = json.loads(data[8:8 + header_len])
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise LineageError(f"{name} has an invalid safetensors header") from exc
        if not isinstance(header, dict):
            raise LineageError(f"{name} has an invalid safetensors header")
        if hashlib.sha256(data).hexdigest() != state["sha256"].get(name):
            raise LineageError(f"{name} does not match the SHA-256 recorded in state.json")
    return state


@contextlib.contextmanager
def materialize_model_version(store: ArtifactStore, version: ModelVersion) -> Iterator[Path]:
    """A temporary checkpoint directory of ``version``; removed on exit."""
    if not version.bundle:
        raise LineageError(f"model version {version.id} was purged; its weights no longer exist")
    with tempfile.TemporaryDirectory(dir=store.root / "tmp") as tmp:
        yield store.materialize(version.bundle, Path(tmp) / "checkpoint")


def register_model_version(
    session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, model: Model,
    checkpoint_dir: Path, parent: ModelVersion | None, dataset_version: DatasetVersion | None, method: str,
    config: dict[str, Any], holdout_ids: Iterable[str], job_id: str | None, actor: str,
    written: set[str] | None = None, held: bool = False,
) -> ModelVersion:
    """Store a checkpoint as the model's next version; aliases that pointed at ``parent`` move to it (the first
    version gets ``production``). The digests of the blobs stored are added to ``written``.

    With ``held`` the version is registered ``held`` (:class:`~service.models.VersionStatus`): no alias moves and it
    sits on no dataset version yet (``dataset_version`` only names the dataset its held-out IDs belong to);
    :func:`release_model_version` puts it on the line, :func:`discard_model_version` removes it."""
    validate_checkpoint_dir(checkpoint_dir)
    session.execute(select(Model.id).where(Model.id == model.id).with_for_update())  # serialise version numbers
    number = (session.execute(select(func.max(ModelVersion.version)).where(
        ModelVersion.model_id == model.id)).scalar_one_or_none() or 0) + 1
    bundle = store.put_bundle(checkpoint_dir)
    if written is not None:
        written.update(bundle.values())
    keys = sorted(trajectory_key(settings.secret_key, dataset_version.dataset_id, i) for i in holdout_ids) \
        if dataset_version is not None else []
    version = ModelVersion(tenant_id=tenant_id, model_id=model.id, version=number,
                           parent_version_id=None if parent is None else parent.id,
                           dataset_version_id=None if dataset_version is None or held else dataset_version.id,
                           method=method, config=config, holdout_ids_sha=keys, bundle=bundle,
                           weights_sha256=bundle["weights.safetensors"], created_by_job_id=job_id,
                           status=VersionStatus.HELD if held else VersionStatus.READY)
    session.add(version)
    session.flush()
    append_event(session, tenant_id=tenant_id, event_type="model.version_created", actor=actor, job_id=job_id,
                 model_id=model.id, model_version_id=version.id,
                 payload={"version": number, "parent_version_id": version.parent_version_id, "method": method,
                          "dataset_version_id": version.dataset_version_id, "weights_sha256": version.weights_sha256,
                          "status": version.status})
    moved_by = f"job:{job_id}" if job_id else actor
    if held:
        return version
    _move_parent_aliases(session, tenant_id=tenant_id, model=model, parent=parent, version=version,
                         moved_by=moved_by, job_id=job_id)
    return version


def _move_parent_aliases(session: Session, *, tenant_id: str, model: Model, parent: ModelVersion | None,
                         version: ModelVersion, moved_by: str, job_id: str | None) -> None:
    if parent is None:
        move_alias(session, tenant_id=tenant_id, model=model, alias=DEFAULT_ALIAS, version=version, moved_by=moved_by,
                   job_id=job_id)
    else:
        pointing = session.execute(select(ModelAlias).where(ModelAlias.model_id == model.id,
                                                            ModelAlias.model_version_id == parent.id)).scalars()
        for alias in list(pointing):
            move_alias(session, tenant_id=tenant_id, model=model, alias=alias.alias, version=version,
                       moved_by=moved_by, job_id=job_id)


def release_model_version(session: Session, *, model: Model, version: ModelVersion, dataset_version: DatasetVersion,
                          actor: str, job_id: str | None) -> None:
    """A ``held`` version becomes the model's current one, exactly as if it had been registered normally: it sits
    on ``dataset_version`` and the aliases that point at its parent move to it (moved by ``actor``)."""
    if version.status != VersionStatus.HELD:
        raise LineageError(f"model version {version.id} is {version.status}, not held")
    parent = session.get(ModelVersion, version.parent_version_id) if version.parent_version_id else None
    version.status, version.dataset_version_id = VersionStatus.READY, dataset_version.id
    session.flush()
    append_event(session, tenant_id=version.tenant_id, event_type="model.version_released", actor=actor,
                 job_id=job_id, model_id=model.id, model_version_id=version.id,
                 payload={"version": version.version, "parent_version_id": version.parent_version_id,
                          "dataset_version_id": dataset_version.id, "weights_sha256": version.weights_sha256})
    _move_parent_aliases(session, tenant_id=version.tenant_id, model=model, parent=parent, version=version,
                         moved_by=actor, job_id=job_id)


def discard_model_version(session: Session, version: ModelVersion, *, actor: str, job_id: str | None,
                          reason: str) -> list[str]:
    """A ``held`` version is given up: ``discarded``, its weights emptied. Returns the blob digests no row
    references any more; the caller records them with :func:`schedule_blob_deletions` (deleted after commit)."""
    if version.status != VersionStatus.HELD:
        raise LineageError(f"model version {version.id} is {version.status}, not held")
    candidates = set((version.bundle or {}).values()) | set((version.reference_bundle or {}).values())
    version.status, version.bundle, version.reference_bundle, version.purged_at = (
        VersionStatus.DISCARDED, {}, None, utcnow())
    session.flush()
    doomed = sorted(candidates - referenced_blobs(session))
    append_event(session, tenant_id=version.tenant_id, event_type="model.version_discarded", actor=actor,
                 job_id=job_id, model_id=version.model_id, model_version_id=version.id,
                 payload={"version": version.version, "reason": reason, "blobs_deleted": len(doomed)})
    return doomed


def register_uploaded_checkpoint(
    session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, model: Model, archive_path: Path,
    dataset_version: DatasetVersion, actor: str,
) -> ModelVersion:
    """Register an uploaded .zip/.tar of a checkpoint directory trained on ``dataset_version``. Its holdout is
    unknown, so it is recorded as empty (the policy audit then has no non-member reference)."""
    with tempfile.TemporaryDirectory(dir=store.root / "tmp") as tmp:
        root = extract_archive(archive_path, Path(tmp) / "x", max_bytes=settings.max_upload_bytes * 4)
        state = validate_checkpoint_dir(root)
        config = state["config"]
        dims = _dataset_dims(store, dataset_version)
        # rff_core.agents.checkpoint writes DiffusionQLConfig.to_dict(): the dimensions are state_dim/action_dim.
        held = (config.get("state_dim"), config.get("action_dim")) if isinstance(config, dict) else (None, None)
        if not all(isinstance(d, int) and not isinstance(d, bool) and d > 0 for d in held):
            raise LineageError(f"state.json's config lacks positive integer state_dim/action_dim (found "
                               f"{held[0]!r}/{held[1]!r})")
        if dims is not None and held != dims:
            raise LineageError(f"the checkpoint's state_dim/action_dim {held[0]}/{held[1]} do not match the dataset "
                               f"version's observation/action dimensions {dims[0]}/{dims[1]}")
        parent = newest_model_version(session, model.id)
        return register_model_version(session, store, settings, tenant_id=tenant_id, model=model,
                                      checkpoint_dir=root, parent=parent, dataset_version=dataset_version,
                                      method="upload", config={"agent": config}, holdout_ids=(), job_id=None,
                                      actor=actor)


def _dataset_dims(store: ArtifactStore, version: DatasetVersion) -> tuple[int, int] | None:
    if not version.bundle or "manifest.json" not in version.bundle:
        return None
    doc = json.load(io.BytesIO(store.read_bytes(version.bundle["manifest.json"])))
    files = doc.get("files", {})
    try:
        return int(files["observations"]["shape"][1]), int(files["actions"]["shape"][1])
    except (KeyError, IndexError, TypeError):
        return None


def move_alias(session: Session, *, tenant_id: str, model: Model, alias: str, version: ModelVersion,
               moved_by: str, job_id: str | None = None) -> AliasMove:
    """Point ``alias`` at ``version`` and append the move to the alias history and the audit log."""
    if version.model_id != model.id:
        raise LineageError("the version belongs to another model")
    row = session.get(ModelAlias, (model.id, alias))
    previous = None if row is None else row.model_version_id
    if row is None:
        session.add(ModelAlias(model_id=model.id, alias=alias, tenant_id=tenant_id, model_version_id=version.id))
    else:
        row.model_version_id, row.updated_at = version.id, utcnow()
    move = AliasMove(tenant_id=tenant_id, model_id=model.id, alias=alias, from_version_id=previous,
                     to_version_id=version.id, moved_by=moved_by)
    session.add(move)
    session.flush()
    append_event(session, tenant_id=tenant_id, event_type="model.alias_moved", actor=moved_by, model_id=model.id,
                 model_version_id=version.id, job_id=job_id, payload={"alias": alias, "from_version_id": previous,
                                                       "to_version_id": version.id})
    return move


def holdout_ids_for_version(session: Session, version: ModelVersion) -> tuple[str, ...]:
    """The live trajectory IDs held out of ``version``'s training."""
    if not version.holdout_ids_sha or version.dataset_version_id is None:
        return ()
    dv = session.get(DatasetVersion, version.dataset_version_id)
    assert dv is not None
    rows = session.execute(select(Trajectory).where(
        Trajectory.dataset_id == dv.dataset_id, Trajectory.id_key.in_(version.holdout_ids_sha),
        Trajectory.status == TrajectoryStatus.ACTIVE).order_by(Trajectory.position)).scalars()
    return tuple(t.external_id for t in rows if t.external_id is not None)


def forget_ids_for_job(session: Session, job: Job) -> tuple[str, ...]:
    """External IDs of the job's deletion-request trajectories that its dataset version still holds."""
    if job.deletion_request_id is None or job.dataset_version_id is None:
        return ()
    dv = session.get(DatasetVersion, job.dataset_version_id)
    assert dv is not None
    numbers = version_numbers(session, dv.dataset_id)
    rows = session.execute(select(Trajectory).join(
        DeletionRequestTrajectory, DeletionRequestTrajectory.trajectory_id == Trajectory.id).where(
        DeletionRequestTrajectory.request_id == job.deletion_request_id).order_by(Trajectory.position)).scalars()
    return tuple(t.external_id for t in rows
                 if t.external_id is not None and t.status == TrajectoryStatus.ACTIVE and is_member(t, dv, numbers))


def needed_dataset_versions(session: Session, dataset_id: str, *, finishing_jobs: Sequence[str] = ()) -> set[str]:
    """Dataset versions of ``dataset_id`` some consumer still needs: the newest version of any model, or an
    unfinished job other than ``finishing_jobs`` and other than a purge job."""
    from service.models import JobStatus

    versions = set(session.execute(select(DatasetVersion.id).where(DatasetVersion.dataset_id == dataset_id)).scalars())
    newest = newest_versions_subquery()
    needed = set(session.execute(select(ModelVersion.dataset_version_id).join(
        newest, (ModelVersion.model_id == newest.c.model_id) & (ModelVersion.version == newest.c.v))).scalars())
    # a job waiting for a person (its held version is built on its base's data) needs that data as much as one
    # that runs: accepting it derives the next version from it. A purge job (service.erasure.purge.PURGE) reads
    # nothing it would need kept: it removes the data itself.
    jobs = select(Job.dataset_version_id).where(Job.status.in_((JobStatus.PENDING, JobStatus.RUNNING,
                                                                JobStatus.NEEDS_ATTENTION)),
                                                Job.kind != "purge")
    if finishing_jobs:
        jobs = jobs.where(Job.id.not_in(list(finishing_jobs)))
    needed.update(session.execute(jobs).scalars())
    return needed & versions


def purge_trajectories(
    session: Session, store: ArtifactStore, settings: Settings, *, tenant_id: str, dataset: Dataset,
    trajectories: Sequence[Trajectory], new_version: DatasetVersion, request_id: str | None, job_id: str | None,
    actor: str, superseded_models: Sequence[ModelVersion] = (), finishing_jobs: Sequence[str] = (),
) -> list[str]:
    """Take ``trajectories`` out of the dataset's line at ``new_version`` and purge what no consumer needs any more
    (see the module docstring): older dataset-version bundles, the rows' raw IDs, ``superseded_models``' weights.
    ``finishing_jobs`` (default: ``job_id``) are the jobs completing in this transaction. Returns the blob
    digests to delete from the store after commit."""
    now = utcnow()
    finishing = tuple(finishing_jobs) or ((job_id,) if job_id else ())
    for t in trajectories:
        if t.dataset_id != dataset.id:
            raise LineageError("a trajectory of another dataset was passed to purge")
        if t.deleted_in_version_id is None:
            t.deleted_in_version_id, t.deleted_at = new_version.id, now
    session.flush()
    needed = needed_dataset_versions(session, dataset.id, finishing_jobs=finishing)
    numbers = version_numbers(session, dataset.id)
    older = list(session.execute(select(DatasetVersion).where(
        DatasetVersion.dataset_id == dataset.id, DatasetVersion.version < new_version.version,
        DatasetVersion.bundle.is_not(None)).order_by(DatasetVersion.version)).scalars())
    still_needed = [dv for dv in older if dv.id in needed]
    candidates: set[str] = set()
    purged_versions = []
    for dv in older:
        if dv.id not in needed:
            candidates.update((dv.bundle or {}).values())
            dv.bundle, dv.purged_at = None, now
            purged_versions.append(dv.id)
    # Every row of the dataset whose last holding version is gone loses its raw ID: this also finishes rows an
    # earlier job could only take out of the line while another model still used them.
    erased, kept = [], []
    pending_rows = session.execute(select(Trajectory).where(
        Trajectory.dataset_id == dataset.id, Trajectory.status == TrajectoryStatus.ACTIVE,
        Trajectory.deleted_in_version_id.is_not(None))).scalars()
    for t in pending_rows:
        if any(is_member(t, dv, numbers) for dv in still_needed):
            kept.append(t.id_key)
        else:
            t.status, t.external_id = TrajectoryStatus.DELETED, None
            erased.append(t.id_key)
    purged_models = []
    for mv in superseded_models:
        if mv.reference_bundle:  # the audit's reference agents were trained on the same data
            candidates.update(mv.reference_bundle.values())
            mv.reference_bundle = None
        if mv.bundle:
            candidates.update(mv.bundle.values())
            mv.bundle, mv.purged_at = {}, now
            purged_models.append(mv.id)
    session.flush()
    doomed = sorted(candidates - referenced_blobs(session))
    append_event(session, tenant_id=tenant_id, event_type="trajectories.purged", actor=actor, job_id=job_id,
                 request_id=request_id, trajectory_keys=[t.id_key for t in trajectories],
                 payload={"dataset_id": dataset.id, "new_dataset_version_id": new_version.id,
                          "purged_dataset_versions": purged_versions, "purged_model_versions": purged_models,
                          "erased_trajectory_keys": sorted(erased), "retained_for_other_models": sorted(kept),
                          "versions_still_in_use": [dv.id for dv in still_needed], "blobs_deleted": len(doomed)})
    return doomed


def referenced_blobs(db: Session | Connection) -> set[str]:
    """Every digest a live dataset-version or model-version bundle points at, and every evidence plot an
    unlearning job's result names (``result["plots"]``: ``{name: sha256}``) (``db``: a session, or a connection
    of its own that sees only what is committed)."""
    used: set[str] = set()
    for (bundle,) in db.execute(select(DatasetVersion.bundle).where(DatasetVersion.bundle.is_not(None))):
        used.update((bundle or {}).values())
    for bundle, references in db.execute(select(ModelVersion.bundle, ModelVersion.reference_bundle)):
        used.update((bundle or {}).values())
        used.update((references or {}).values())
    for (plots,) in db.execute(select(Job.result["plots"]).where(Job.kind == "unlearn", Job.result.is_not(None))):
        if isinstance(plots, dict):
            used.update(str(d) for d in plots.values())
    return used


def schedule_blob_deletions(session: Session, digests: Sequence[str], *, job_id: str | None) -> None:
    """Record blobs a purge in this transaction doomed (``blob_deletions``): they are deleted after the commit
    (:func:`drain_blob_deletions`), by the writer or, if it died first, by the sweeper."""
    session.add_all([BlobDeletion(digest=d, job_id=job_id) for d in digests])


def drain_blob_deletions(session: Session, store: ArtifactStore, *, job_id: str | None = None) -> list[str]:
    """Delete the blobs recorded by :func:`schedule_blob_deletions` (of ``job_id``, or all) that no row references
    now, and their records; returns the digests removed from the store."""
    query = select(BlobDeletion)
    if job_id is not None:
        query = query.where(BlobDeletion.job_id == job_id)
    rows = list(session.execute(query.with_for_update()).scalars())
    if not rows:
        return []
    used = referenced_blobs(session)
    removed = store.delete(sorted({r.digest for r in rows} - used))
    for row in rows:
        session.delete(row)
    session.flush()
    return removed


def collect_garbage(session: Session, store: ArtifactStore, *, min_age_s: float = 3600.0) -> list[str]:
    """Delete blobs no row references: first those a committed purge doomed (:func:`drain_blob_deletions`; the
    writer died before deleting them), whatever their age; then every other unreferenced blob older than
    ``min_age_s`` — those of writes that were killed or rolled back after storing their blobs (personal data no
    purge would reach otherwise). The age guard spares the blobs of uploads and result writes still in flight,
    which no committed row references yet."""
    import time as _time

    removed = drain_blob_deletions(session, store)
    used = referenced_blobs(session)
    cutoff = _time.time() - min_age_s
    orphans = [digest for digest, mtime in store.blobs() if digest not in used and mtime < cutoff]
    return removed + store.delete(orphans)
