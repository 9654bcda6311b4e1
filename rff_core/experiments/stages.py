"""The stage runner every experiment shares: content-addressed, atomic, resumable stages.

A *stage* is one unit of work (collect the data, train the base agent, prepare shadows, one unlearning run,
one audit, one evaluation) identified by a JSON *key* that holds everything its output depends on: its
config, and the digests of the stages it reads (so a changed upstream stage changes every key below it). The
key's SHA-256 names the stage directory::

    <root>/<kind>/<label>-<digest[:12]>/           finished stage (stage.json + whatever it wrote)
    <root>/<kind>/<label>-<digest[:12]>.partial/   work in progress

* A finished stage is never recomputed: :meth:`StageRunner.run` reads its ``stage.json`` (the key, the JSON
  result and the time it took) and returns it. A changed config gives a different digest, so a stale stage is
  never silently reused; it simply stays on disk beside the new one.
* The compute function writes into the ``.partial`` directory. It is kept across interruptions, so a stage that
  is resumable itself (collection, base-agent training) continues from its own checkpoints there. When the
  function returns, ``stage.json`` is written atomically (temporary file + ``os.replace``) and the directory is
  renamed into place in one step, so a stage is either absent or complete.
* Deleting a finished stage's directory makes the next call recompute that stage alone: stages below it keep
  their digests (the key of a stage holds its inputs' *keys*, not their files).

:attr:`StageRunner.computed` and :attr:`StageRunner.reused` list what a call did, for logs and tests.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rff_core.audit.report import to_jsonable

__all__ = ["STAGE_FILE", "STAGE_FORMAT", "StageError", "StageRecord", "StageRunner", "atomic_write_text",
           "key_digest"]

STAGE_FORMAT = "rff-experiment-stage/1"
STAGE_FILE = "stage.json"
_LABEL = re.compile(r"[^A-Za-z0-9_.=+-]+")


class StageError(RuntimeError):
    """A stage directory does not hold what its name promises."""


def _canonical(key: Mapping[str, Any]) -> str:
    return json.dumps(to_jsonable(dict(key)), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def key_digest(key: Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of ``key`` (sorted keys; non-finite floats as null)."""
    return hashlib.sha256(_canonical(key).encode("ascii")).hexdigest()


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary sibling, fsync and ``os.replace`` (never half-written)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:12]}"
    try:
        with tmp.open("w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


@dataclass(frozen=True)
class StageRecord:
    """A finished stage: where it lives, what identified it and the JSON result it returned."""

    kind: str
    label: str
    key: dict[str, Any]
    digest: str
    path: Path
    result: dict[str, Any]
    seconds: float
    """Wall time of the compute function when the stage was computed (also when it is reused later)."""
    reused: bool
    """True when this call found the stage on disk."""

    @property
    def name(self) -> str:
        return f"{self.kind}/{self.path.name}"


@dataclass
class StageRunner:
    """Runs or reuses stages under ``root``; ``log`` (if given) receives one line per stage."""

    root: Path
    log: Callable[[str], None] | None = None
    computed: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    def location(self, kind: str, label: str, key: Mapping[str, Any]) -> Path:
        """The directory a stage with this key has (or would have) when finished."""
        safe = _LABEL.sub("_", label).strip("_") or "stage"
        return self.root / kind / f"{safe}-{key_digest(key)[:12]}"

    def run(
        self, kind: str, label: str, key: Mapping[str, Any], compute: Callable[[Path], Mapping[str, Any]]
    ) -> StageRecord:
        """The finished stage for ``key``: read from disk, or computed by ``compute(work_dir) -> JSON result``."""
        key = json.loads(_canonical(key))
        digest = key_digest(key)
        final = self.location(kind, label, key)
        stage_file = final / STAGE_FILE
        if stage_file.is_file():
            doc = json.loads(stage_file.read_text())
            if doc.get("format") != STAGE_FORMAT or doc.get("digest") != digest or doc.get("key") != key:
                raise StageError(f"{final} does not hold the stage for this key (format or key differs)")
            record = StageRecord(kind, label, key, digest, final, doc["result"], float(doc["seconds"]), True)
            self.reused.append(record.name)
            if self.log is not None:
                self.log(f"[stage] reuse   {record.name}")
            return record
        work = final.with_name(final.name + ".partial")
        work.mkdir(parents=True, exist_ok=True)
        if self.log is not None:
            self.log(f"[stage] compute {kind}/{final.name}")
        start = time.perf_counter()
        result = to_jsonable(dict(compute(work)))
        seconds = time.perf_counter() - start
        doc = {"format": STAGE_FORMAT, "kind": kind, "label": label, "digest": digest, "key": key,
               "result": result, "seconds": seconds, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        atomic_write_text(work / STAGE_FILE, json.dumps(doc, indent=2, sort_keys=True) + "\n")
        if final.exists():  # an older directory without stage.json (cannot be a finished stage: checked above)
            shutil.rmtree(final)
        work.rename(final)
        record = StageRecord(kind, label, key, digest, final, result, seconds, False)
        self.computed.append(record.name)
        if self.log is not None:
            self.log(f"[stage] done    {record.name} in {seconds:.1f}s")
        return record
