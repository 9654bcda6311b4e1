"""Keyed hashes: API keys (stored only as HMACs) and trajectory IDs (stored in the audit log only as HMACs).

An API key reads ``rff_<prefix>_<secret>``: the prefix finds the row, the HMAC-SHA256 of the whole key under the
deployment's secret key is compared in constant time. A trajectory ID's keyed hash is HMAC-SHA256 over
``dataset id ‖ 0x00 ‖ trajectory ID``, so the log proves which trajectory was erased to whoever holds the
ID, without keeping the ID.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
from typing import Any

__all__ = [
    "SCOPES",
    "canonical_json",
    "generate_api_key",
    "hash_api_key",
    "split_api_key",
    "trajectory_key",
    "verify_api_key",
]

SCOPES = ("requester", "operator", "auditor", "admin")
"""requester: submit deletion requests and read jobs; operator: datasets, models, training, aliases;
auditor: audit events, chain verification, certificates; admin: everything, including API keys."""

_KEY_PREFIX = "rff"


def canonical_json(value: Any) -> bytes:
    """Deterministic JSON (sorted keys, no spaces, UTF-8): what every hash in the service is computed over."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


def _hmac(secret_key: str, message: bytes) -> str:
    return hmac.new(secret_key.encode(), message, hashlib.sha256).hexdigest()


def generate_api_key() -> tuple[str, str]:
    """A new key: (full key shown once to the caller, its public prefix)."""
    prefix = secrets.token_hex(6)
    return f"{_KEY_PREFIX}_{prefix}_{secrets.token_urlsafe(32)}", prefix


def split_api_key(key: str) -> str | None:
    """The prefix of a well-formed key, else None."""
    parts = key.split("_", 2)
    if len(parts) != 3 or parts[0] != _KEY_PREFIX or len(parts[1]) != 12 or len(parts[2]) < 16:
        return None
    return parts[1]


def hash_api_key(secret_key: str, key: str) -> str:
    return _hmac(secret_key, b"api-key\x00" + key.encode())


def verify_api_key(secret_key: str, key: str, stored_hash: str) -> bool:
    return hmac.compare_digest(hash_api_key(secret_key, key), stored_hash)


def trajectory_key(secret_key: str, dataset_id: str, trajectory_id: str) -> str:
    return _hmac(secret_key, b"trajectory\x00" + dataset_id.encode() + b"\x00" + trajectory_id.encode())
