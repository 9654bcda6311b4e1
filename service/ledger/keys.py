"""The log's checkpoint-signing key, from the settings.

``RFF_LOG_SIGNING_KEY`` (a C2SP signed-note private key string) or ``RFF_LOG_SIGNING_KEY_FILE`` (a file holding
one). Without either, development and test deployments generate a key named ``RFF_LOG_ORIGIN`` on first use and
keep it in ``<data dir>/log-signing.key`` (mode 0600, created exclusively, so processes sharing the directory
agree on one key); production refuses, as it refuses placeholder secrets (``service.settings``) — but here, in
the API's startup, not in the settings' validation: only the processes that sign checkpoints (the API) hold
the key, never the workers. ``RFF_LOG_PUBLIC_KEY``, when set, must be the signing key's verifier key.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from service.ledger.signed_note import NoteError, Signer, Verifier
from service.settings import Settings

__all__ = ["DEV_KEY_FILE", "LogKeyError", "log_signer"]

DEV_KEY_FILE = "log-signing.key"

_cache: dict[tuple[object, ...], Signer] = {}


class LogKeyError(RuntimeError):
    """No usable signing key for this deployment."""


def _dev_key(path: Path, name: str) -> Signer:
    with contextlib.suppress(FileNotFoundError):
        return Signer.parse(path.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    signer = Signer.generate(name)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another process of this deployment wrote it first: use that one
        return Signer.parse(path.read_text())
    with os.fdopen(fd, "w") as f:
        f.write(signer.private_key_string() + "\n")
    return signer


def _load(settings: Settings) -> Signer:
    try:
        if settings.log_signing_key:
            return Signer.parse(settings.log_signing_key)
        if settings.log_signing_key_file:
            return Signer.parse(Path(settings.log_signing_key_file).read_text())
    except (OSError, NoteError) as exc:
        raise LogKeyError(f"RFF_LOG_SIGNING_KEY / RFF_LOG_SIGNING_KEY_FILE is not a usable signed-note private key: "
                          f"{exc}") from exc
    if settings.env == "production":
        raise LogKeyError("RFF_LOG_SIGNING_KEY (or RFF_LOG_SIGNING_KEY_FILE) is required in production: the key "
                          "that signs the audit log's checkpoints ('rff-service generate-log-key' makes one)")
    return _dev_key(settings.data_dir.resolve() / DEV_KEY_FILE, settings.log_origin)


def log_signer(settings: Settings) -> Signer:
    """The deployment's signing key (loaded once per process and settings); :class:`LogKeyError` when there is
    none or it does not match ``RFF_LOG_PUBLIC_KEY``."""
    cache_key = (settings.env, settings.log_signing_key, settings.log_signing_key_file,
                 settings.data_dir.resolve(), settings.log_origin, settings.log_public_key)
    signer = _cache.get(cache_key)
    if signer is None:
        signer = _load(settings)
        if settings.log_public_key:
            try:
                pinned = Verifier.parse(settings.log_public_key)
            except NoteError as exc:
                raise LogKeyError(f"RFF_LOG_PUBLIC_KEY is not a verifier key: {exc}") from exc
            if pinned != signer.verifier:
                raise LogKeyError(f"the signing key's verifier key {signer.verifier} is not RFF_LOG_PUBLIC_KEY "
                                  f"({pinned})")
        _cache[cache_key] = signer
    return signer
