"""C2SP tlog-checkpoint (https://c2sp.org/tlog-checkpoint): the signed statement of the log's size and root.

The checkpoint is the text of a signed note (:mod:`service.ledger.signed_note`)::

    checkpoint = origin "\\n" decimal(tree_size) "\\n" base64(root_hash) "\\n" { extension_line "\\n" }

    symbol      meaning
    origin      the log's name (``RFF_LOG_ORIGIN``, a schema-less URL such as ``rff.example.org/audit-log``)
    tree_size   how many audit events the tree holds (events seq 1 … tree_size, leaves 0 … tree_size − 1)
    root_hash   MTH of those leaves (:mod:`service.ledger.merkle`), 32 bytes

The service writes no extension lines (it reads and ignores others'). A checkpoint says nothing but the size and
root, so for one key and one log it is a function of the size: signing it twice gives the same note (Ed25519 is
deterministic), and any two checkpoints of one log are compared by a consistency proof.
"""

from __future__ import annotations

import base64
import binascii
import re
from dataclasses import dataclass

from service.ledger.signed_note import NoteError, Signer, Verifier, open_note

__all__ = ["Checkpoint", "CheckpointError", "open_checkpoint"]

_SIZE = re.compile(r"0|[1-9][0-9]*")


class CheckpointError(NoteError):
    """A note whose text is not a checkpoint."""


@dataclass(frozen=True)
class Checkpoint:
    origin: str
    size: int
    root: bytes

    def body(self) -> str:
        return f"{self.origin}\n{self.size}\n{base64.b64encode(self.root).decode()}\n"

    def sign(self, signer: Signer) -> str:
        return signer.sign(self.body())

    @classmethod
    def parse_body(cls, text: str) -> Checkpoint:
        lines = text.split("\n")
        if len(lines) < 4 or lines[-1] != "":
            raise CheckpointError("a checkpoint's text is its origin, tree size and root hash, one per line")
        origin, size, root = lines[0], lines[1], lines[2]
        if not origin or not _SIZE.fullmatch(size):
            raise CheckpointError(f"the checkpoint's origin {origin!r} or tree size {size!r} is malformed")
        try:
            digest = base64.b64decode(root, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise CheckpointError("the checkpoint's root hash is not base64") from exc
        if len(digest) != 32:
            raise CheckpointError("the checkpoint's root hash is not 32 bytes")
        return cls(origin, int(size), digest)


def open_checkpoint(note: str, verifier: Verifier, *, origin: str | None = None) -> Checkpoint:
    """The checkpoint of a note signed by ``verifier`` (and of ``origin``, when given); signed-note errors as
    :func:`service.ledger.signed_note.open_note` raises them, :class:`CheckpointError` for a wrong text."""
    checkpoint = Checkpoint.parse_body(open_note(note, verifier))
    if origin is not None and checkpoint.origin != origin:
        raise CheckpointError(f"the checkpoint is of the log {checkpoint.origin!r}, not {origin!r}")
    return checkpoint
