"""C2SP signed-note (https://c2sp.org/signed-note) with Ed25519 keys: signing, verifying, key strings.

A note is a UTF-8 text ending in a newline, a blank line, and one signature line per signer::

    note       = text "\\n" { "— " name " " base64( key_id ‖ signature ) "\\n" }
    key_id     = SHA-256( name ‖ 0x0A ‖ 0x01 ‖ public_key )[0:4]        (0x01: the Ed25519 signature type)
    signature  = Ed25519( private_key, text )

    symbol       meaning
    name         the key's name (non-empty, no spaces, no "+"); the log's keys are named by its origin
    public_key   the 32-byte Ed25519 public key
    "— "         U+2014 EM DASH and a space

Keys travel as the strings of Go's ``golang.org/x/mod/sumdb/note`` (what ``note.GenerateKey`` prints and every
signed-note verifier reads)::

    verifier key  name "+" hex(key_id) "+" base64( 0x01 ‖ public_key )
    private key   "PRIVATE+KEY+" name "+" hex(key_id) "+" base64( 0x01 ‖ seed )

A note verifies under a key when it carries a line with that key's name and ID whose signature checks; lines of
other keys are ignored (a note may carry witnesses' cosignatures). The errors say which: no line for the key
(:class:`NoSignature`: signed by someone else), or a line for it whose signature does not check
(:class:`BadSignature`: the text or the signature was altered).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import re
from dataclasses import dataclass

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

__all__ = ["ALG_ED25519", "BadSignature", "NoSignature", "NoteError", "Signer", "Verifier", "key_id", "open_note",
           "split_note"]

ALG_ED25519 = 0x01
_DASH = "\u2014 "
_NAME = re.compile(r"[^\s+]+")


class NoteError(ValueError):
    """A malformed note or key string."""


class NoSignature(NoteError):
    """The note carries no signature line of the key asked for."""


class BadSignature(NoteError):
    """The note carries a line of the key asked for, and its signature does not verify."""


def key_id(name: str, public_key: bytes) -> bytes:
    return hashlib.sha256(name.encode() + b"\n" + bytes([ALG_ED25519]) + public_key).digest()[:4]


def _check_name(name: str) -> str:
    if not _NAME.fullmatch(name):
        raise NoteError(f"a signed-note key name must be non-empty, without spaces or '+': {name!r}")
    return name


def _b64(text: str, what: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise NoteError(f"{what} is not valid base64") from exc


@dataclass(frozen=True)
class Verifier:
    name: str
    public_key: bytes

    @property
    def key_id(self) -> bytes:
        return key_id(self.name, self.public_key)

    def __str__(self) -> str:
        return f"{self.name}+{self.key_id.hex()}+{base64.b64encode(bytes([ALG_ED25519]) + self.public_key).decode()}"

    @classmethod
    def parse(cls, text: str) -> Verifier:
        """A verifier key string (``name+hex8+base64``; the base64 may itself hold '+')."""
        parts = text.strip().split("+", 2)
        if len(parts) != 3 or not re.fullmatch(r"[0-9a-f]{8}", parts[1]):
            raise NoteError("a verifier key reads name+<8 hex digits>+<base64 of the type and public key>")
        name, hex_id, encoded = parts
        raw = _b64(encoded, "the verifier key's key")
        if len(raw) != 33 or raw[0] != ALG_ED25519:
            raise NoteError("the verifier key is not an Ed25519 key (type 0x01 and 32 bytes)")
        verifier = cls(_check_name(name), raw[1:])
        if verifier.key_id.hex() != hex_id:
            raise NoteError(f"the verifier key's ID {hex_id} does not match its name and key "
                            f"({verifier.key_id.hex()})")
        return verifier

    def verify(self, text: bytes, signature: bytes) -> bool:
        try:
            Ed25519PublicKey.from_public_bytes(self.public_key).verify(signature, text)
        except InvalidSignature:
            return False
        return True


class Signer:
    """An Ed25519 signing key with its signed-note name."""

    def __init__(self, name: str, private_key: Ed25519PrivateKey) -> None:
        self.name = _check_name(name)
        self._key = private_key
        self.verifier = Verifier(name, private_key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw))

    @classmethod
    def generate(cls, name: str) -> Signer:
        return cls(name, Ed25519PrivateKey.generate())

    @classmethod
    def parse(cls, text: str) -> Signer:
        """A private key string (``PRIVATE+KEY+name+hex8+base64``)."""
        parts = text.strip().split("+", 4)
        if len(parts) != 5 or parts[:2] != ["PRIVATE", "KEY"] or not re.fullmatch(r"[0-9a-f]{8}", parts[3]):
            raise NoteError("a signed-note private key reads PRIVATE+KEY+name+<8 hex digits>+<base64 of the type "
                            "and seed>")
        raw = _b64(parts[4], "the private key")
        if len(raw) != 33 or raw[0] != ALG_ED25519:
            raise NoteError("the private key is not an Ed25519 key (type 0x01 and a 32-byte seed)")
        signer = cls(parts[2], Ed25519PrivateKey.from_private_bytes(raw[1:]))
        if signer.verifier.key_id.hex() != parts[3]:
            raise NoteError("the private key's ID does not match its name and key")
        return signer

    def private_key_string(self) -> str:
        from cryptography.hazmat.primitives.serialization import NoEncryption, PrivateFormat

        seed = self._key.private_bytes(Encoding.Raw, PrivateFormat.Raw, NoEncryption())
        return (f"PRIVATE+KEY+{self.name}+{self.verifier.key_id.hex()}+"
                f"{base64.b64encode(bytes([ALG_ED25519]) + seed).decode()}")

    def signature_line(self, text: str) -> str:
        signature = self._key.sign(text.encode())
        return f"{_DASH}{self.name} {base64.b64encode(self.verifier.key_id + signature).decode()}\n"

    def sign(self, text: str) -> str:
        """The signed note of ``text`` (which must end in a newline and hold no blank line at its end)."""
        if not text.endswith("\n") or text.endswith("\n\n"):
            raise NoteError("a note's text ends in exactly one newline")
        return text + "\n" + self.signature_line(text)


def split_note(note: str) -> tuple[str, list[tuple[str, bytes, bytes]]]:
    """The note's text and its signature lines as (name, key ID, signature)."""
    cut = note.rfind("\n\n")
    if cut < 0 or not note.endswith("\n"):
        raise NoteError("a signed note is its text, a blank line and signature lines, each ending in a newline")
    text, block = note[:cut + 1], note[cut + 2:]
    signatures = []
    for line in block.splitlines():
        if not line.startswith(_DASH):
            raise NoteError(f"a signature line starts with '— ': {line[:40]!r}")
        name, _, encoded = line[len(_DASH):].partition(" ")
        raw = _b64(encoded, f"the signature of {name!r}")
        if len(raw) < 5:
            raise NoteError(f"the signature of {name!r} is too short")
        signatures.append((name, raw[:4], raw[4:]))
    if not signatures:
        raise NoteError("the note carries no signature line")
    return text, signatures


def open_note(note: str, verifier: Verifier) -> str:
    """The note's text, once a signature of ``verifier`` on it checks; :class:`NoSignature` or
    :class:`BadSignature` otherwise."""
    text, signatures = split_note(note)
    mine = [sig for name, kid, sig in signatures if name == verifier.name and kid == verifier.key_id]
    if not mine:
        others = ", ".join(f"{name}+{kid.hex()}" for name, kid, _ in signatures)
        raise NoSignature(f"the note is not signed by {verifier.name}+{verifier.key_id.hex()} (it carries "
                          f"signatures of {others})")
    if not any(verifier.verify(text.encode(), sig) for sig in mine):
        raise BadSignature(f"the signature of {verifier.name}+{verifier.key_id.hex()} does not verify: the note's "
                           "text or its signature was altered")
    return text
