#!/usr/bin/env python3
"""Verify an RFF deletion certificate offline with nothing but Python's standard library and ``cryptography``.

    python verify_certificate_standalone.py CERT.json --public-key KEY
        [--earlier-checkpoint OLD.txt --consistency-proof PROOF.json]

CERT.json is what ``GET /v1/certificates/{id}`` returns; KEY the log's verifier key (``GET /.well-known/rff-log-key``,
or a file holding it), which you should have obtained once and kept, not from the certificate. This script is
written against the published formats only, not against the service's code, so it doubles as their
specification in executable form:

* RFC 8785 (JCS) canonical JSON, implemented below (``jcs``);
* the certificate: ``certificate_sha256 = SHA-256(JCS(certificate))``, and the audit entry's payload records it;
* the audit entry's chain hash: ``SHA-256(sorted compact JSON of the entry without prev_hash/hash ‖ prev_hash)``
  (Python's ``json.dumps(sort_keys=True, separators=(",", ":"), ensure_ascii=False)``);
* RFC 9162 Merkle trees: leaf = ``SHA-256(0x00 ‖ JCS(entry))``, node = ``SHA-256(0x01 ‖ left ‖ right)``,
  inclusion (§2.1.3.2) and consistency (§2.1.4.2) verification as the RFC writes them;
* C2SP signed-note (Ed25519; key ID = first 4 bytes of SHA-256(name ‖ 0x0A ‖ 0x01 ‖ public key)) and
  C2SP tlog-checkpoint (origin, tree size, base64 root).

Prints one line per part and exits 0 when all pass, 1 when one fails.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import math
import sys
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

CHAINED = ("seq", "id", "tenant_id", "created_at", "event_type", "actor", "model_id", "model_version_id",
           "request_id", "job_id", "trajectory_keys", "payload")


# --- RFC 8785 -----------------------------------------------------------------------------------------------------

def _jcs_number(x: float | int) -> str:
    if isinstance(x, int):
        if abs(x) > 2**53 - 1:
            raise ValueError(f"{x} is outside the integers JSON numbers hold exactly")
        return str(x)
    if not math.isfinite(x):
        raise ValueError("JSON has no NaN or infinity")
    if x == 0:
        return "0"
    sign = "-" if x < 0 else ""
    text = repr(abs(x))  # the shortest digits that round-trip, as ECMAScript picks them
    mantissa, _, exponent = text.partition("e")
    whole, _, fraction = mantissa.partition(".")
    digits = whole + fraction
    point = len(whole) + int(exponent or 0)  # digits before the decimal point
    stripped = digits.lstrip("0")
    point -= len(digits) - len(stripped)
    digits = stripped.rstrip("0")
    k, n = len(digits), point
    if k <= n <= 21:
        out = digits + "0" * (n - k)
    elif 0 < n <= 21:
        out = digits[:n] + "." + digits[n:]
    elif -6 < n <= 0:
        out = "0." + "0" * -n + digits
    else:
        e = n - 1
        out = (digits[0] + ("." + digits[1:] if k > 1 else "")) + "e" + ("+" if e >= 0 else "-") + str(abs(e))
    return sign + out


def _jcs(value: object) -> str:
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    if isinstance(value, int | float):
        return _jcs_number(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ",".join(_jcs(v) for v in value) + "]"
    if isinstance(value, dict):
        keys = sorted(value, key=lambda k: k.encode("utf-16-be"))  # by UTF-16 code units
        return "{" + ",".join(json.dumps(k, ensure_ascii=False) + ":" + _jcs(value[k]) for k in keys) + "}"
    raise ValueError(f"not JSON: {type(value).__name__}")


def jcs(value: object) -> bytes:
    return _jcs(value).encode("utf-8")


# --- RFC 9162 -----------------------------------------------------------------------------------------------------

def _node(left: bytes, right: bytes) -> bytes:
    return hashlib.sha256(b"\x01" + left + right).digest()


def inclusion_root(index: int, size: int, leaf: bytes, path: list[bytes]) -> bytes | None:
    """§2.1.3.2: the root the path leads to, or None when it cannot be a proof for this index and size."""
    if index >= size:
        return None
    fn, sn, r = index, size - 1, leaf
    for p in path:
        if sn == 0:
            return None
        if fn % 2 == 1 or fn == sn:
            r = _node(p, r)
            while fn % 2 == 0 and fn != 0:
                fn, sn = fn >> 1, sn >> 1
        else:
            r = _node(r, p)
        fn, sn = fn >> 1, sn >> 1
    return r if sn == 0 else None


def consistent(first: int, second: int, first_root: bytes, second_root: bytes, path: list[bytes]) -> bool:
    """§2.1.4.2 (sizes 0 and equal sizes: an empty proof, and equal roots for equal sizes)."""
    if first > second:
        return False
    if first == 0 or first == second:
        return not path and (first == 0 or first_root == second_root)
    if not path:
        return False
    if first & (first - 1) == 0:
        path = [first_root, *path]
    fn, sn = first - 1, second - 1
    while fn % 2 == 1:
        fn, sn = fn >> 1, sn >> 1
    fr = sr = path[0]
    for c in path[1:]:
        if sn == 0:
            return False
        if fn % 2 == 1 or fn == sn:
            fr, sr = _node(c, fr), _node(c, sr)
            while fn % 2 == 0 and fn != 0:
                fn, sn = fn >> 1, sn >> 1
        else:
            sr = _node(sr, c)
        fn, sn = fn >> 1, sn >> 1
    return fr == first_root and sr == second_root and sn == 0


# --- C2SP signed-note and tlog-checkpoint -------------------------------------------------------------------------

def parse_verifier_key(text: str) -> tuple[str, bytes, bytes]:
    name, key_id_hex, encoded = text.strip().split("+", 2)
    raw = base64.b64decode(encoded, validate=True)
    if len(raw) != 33 or raw[0] != 1:
        raise ValueError("not an Ed25519 signed-note verifier key")
    key_id = hashlib.sha256(name.encode() + b"\n" + raw).digest()[:4]
    if key_id.hex() != key_id_hex:
        raise ValueError("the verifier key's ID does not match its name and key")
    return name, key_id, raw[1:]


def open_checkpoint(note: str, key: tuple[str, bytes, bytes]) -> tuple[str, int, bytes]:
    """(origin, size, root) of a note signed by ``key``; ValueError saying what is wrong."""
    name, key_id, public = key
    cut = note.rfind("\n\n")
    if cut < 0:
        raise ValueError("not a signed note")
    text = note[:cut + 1]
    ok = seen = False
    for line in note[cut + 2:].splitlines():
        if not line.startswith("\u2014 "):
            raise ValueError("malformed signature line")
        signer, _, encoded = line[2:].partition(" ")
        raw = base64.b64decode(encoded, validate=True)
        if signer == name and raw[:4] == key_id:
            seen = True
            try:
                Ed25519PublicKey.from_public_bytes(public).verify(raw[4:], text.encode())
                ok = True
            except InvalidSignature:
                pass
    if not seen:
        raise ValueError(f"the checkpoint carries no signature of {name}+{key_id.hex()}")
    if not ok:
        raise ValueError(f"the signature of {name}+{key_id.hex()} does not verify")
    lines = text.split("\n")
    if len(lines) < 4 or not lines[1].isdigit():
        raise ValueError("the note is not a checkpoint")
    root = base64.b64decode(lines[2], validate=True)
    if len(root) != 32:
        raise ValueError("the checkpoint's root is not 32 bytes")
    return lines[0], int(lines[1]), root


# --- the certificate ----------------------------------------------------------------------------------------------

def verify(doc: dict, key: tuple[str, bytes, bytes], earlier: str | None = None,
           consistency: dict | None = None) -> list[tuple[str, bool, str]]:
    out: list[tuple[str, bool, str]] = []
    body, entry = doc["certificate"], doc["audit_entry"]
    digest = hashlib.sha256(jcs(body)).hexdigest()
    out.append(("certificate_hash", digest == doc["certificate_sha256"], digest))
    chained = {k: entry[k] for k in CHAINED}
    encoded = json.dumps(chained, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    chain_hash = hashlib.sha256(encoded.encode() + entry["prev_hash"].encode()).hexdigest()
    out.append(("audit_entry", chain_hash == entry["hash"] and doc["leaf_index"] == entry["seq"] - 1,
                f"event {entry['seq']}"))
    payload = entry["payload"]
    out.append(("entry_binding", payload.get("certificate_sha256") == doc["certificate_sha256"]
                and payload.get("certificate_id") == body.get("certificate_id")
                and entry["event_type"] == ("purge.completed" if body.get("kind") == "purge"
                                            else "unlearning.completed")
                and entry["tenant_id"] == body.get("tenant_id"),
                "the entry records the certificate's hash"))
    try:
        origin, size, root = open_checkpoint(doc["checkpoint"], key)
        out.append(("checkpoint_signature", True, f"{origin} size {size}"))
    except ValueError as exc:
        out.append(("checkpoint_signature", False, str(exc)))
        out.append(("inclusion_proof", False, "no trusted checkpoint"))
        return out
    leaf = hashlib.sha256(b"\x00" + jcs(entry)).digest()
    path = [base64.b64decode(p, validate=True) for p in doc["inclusion_proof"]]
    found = inclusion_root(doc["leaf_index"], doc["tree_size"], leaf, path)
    out.append(("inclusion_proof", size == doc["tree_size"] and found == root,
                f"leaf {doc['leaf_index']} of {doc['tree_size']}"))
    if earlier is not None:
        try:
            _, old_size, old_root = open_checkpoint(earlier, key)
        except ValueError as exc:
            out.append(("consistency", False, f"earlier checkpoint: {exc}"))
            return out
        (m, m_root), (n, n_root) = sorted([(old_size, old_root), (size, root)])
        proof = [base64.b64decode(p, validate=True) for p in (consistency or {}).get("proof", [])]
        sizes_ok = (m == n) or ((consistency or {}).get("first"), (consistency or {}).get("second")) == (m, n)
        out.append(("consistency", sizes_ok and consistent(m, n, m_root, n_root, proof), f"{m} → {n}"))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("certificate")
    parser.add_argument("--public-key", required=True)
    parser.add_argument("--earlier-checkpoint")
    parser.add_argument("--consistency-proof")
    args = parser.parse_args(argv)
    key_text = args.public_key
    if Path(key_text).is_file():
        key_text = Path(key_text).read_text()
    key = parse_verifier_key(key_text)
    doc = json.loads(Path(args.certificate).read_text())
    earlier = Path(args.earlier_checkpoint).read_text() if args.earlier_checkpoint else None
    consistency = json.loads(Path(args.consistency_proof).read_text()) if args.consistency_proof else None
    results = verify(doc, key, earlier, consistency)
    for part, ok, detail in results:
        print(f"{'ok  ' if ok else 'FAIL'} {part}: {detail}")
    failed = [part for part, ok, _ in results if not ok]
    print("certificate verified" if not failed else f"certificate NOT verified: {', '.join(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
