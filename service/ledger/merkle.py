"""RFC 9162 (RFC 6962) Merkle tree hashes, inclusion and consistency proofs, and their verification.

The tree over an ordered list of entries ``D[n] = {d_0 … d_{n-1}}`` (RFC 9162 §2.1.1)::

    MTH({})   = SHA-256()
    MTH({d})  = SHA-256(0x00 ‖ d)                                     (a leaf)
    MTH(D[n]) = SHA-256(0x01 ‖ MTH(D[0:k]) ‖ MTH(D[k:n])),  n > 1     (a node)

    symbol      meaning
    n           tree size (number of leaves)
    k           the largest power of two smaller than n (the RFC's split of a non-power-of-two size)
    D[a:b]      the entries a … b-1
    (ℓ, i)      the perfect subtree of height ℓ over D[i·2^ℓ : (i+1)·2^ℓ] ("node" below); its hash never changes
                once its last leaf is appended, which is what makes storing it worthwhile
    PATH(m, D[n])   the inclusion proof of leaf m (§2.1.3.1); PROOF(m, D[n]) the consistency proof of the first m
                    leaves in the tree of n (§2.1.4.1); both are verified with the RFC's own algorithms
                    (§2.1.3.2, §2.1.4.2): :func:`root_from_inclusion`, :func:`verify_consistency`

Every range the two proof recursions name is *aligned*: it starts at a multiple of a power of two at least its
length, so it splits into at most ⌈log₂ n⌉ perfect nodes (the binary digits of its length) and its hash is the
right-fold of theirs. All but one of a proof's ranges are perfect nodes themselves (once the recursion turns
left it stays inside a perfect subtree; the one range cut by the tree's right edge is the exception), so a store
of every perfect node's hash (2n − popcount(n) of them) answers a proof with at most 2⌈log₂ n⌉ node reads in
one batch (:func:`proof_nodes`: at most 25 for an inclusion and 26 for a consistency proof in a tree of 10⁶
leaves) and as many hashes, never touching the leaves; the root of size n is popcount(n) reads.
Appending one leaf writes it and the nodes it completes (one on average, at most log₂ n) from the tree's right
edge (:class:`Frontier`, the O(log n) perfect nodes of the binary digits of n).
"""

from __future__ import annotations

import hashlib
from collections.abc import Collection, Iterable, Mapping, Sequence
from typing import Protocol

__all__ = ["EMPTY_ROOT", "Frontier", "MemoryNodes", "Node", "NodeSource", "ProofError", "consistency_proof",
           "consistency_ranges", "inclusion_proof", "inclusion_ranges", "leaf_hash", "node_hash", "perfect_nodes",
           "proof_nodes", "range_hash", "root", "root_from_inclusion", "verify_consistency", "verify_inclusion"]

EMPTY_ROOT = hashlib.sha256(b"").digest()

Node = tuple[int, int]
"""(level, index): the perfect subtree over leaves index·2^level … (index+1)·2^level − 1."""


class ProofError(ValueError):
    """A proof that does not verify, with what went wrong."""


def leaf_hash(data: bytes) -> bytes:
    return hashlib.sha256(b"\x00" + data).digest()


def node_hash(left: bytes, right: bytes) -> bytes:
    return hashlib.sha256(b"\x01" + left + right).digest()


def _split(n: int) -> int:
    """The largest power of two smaller than ``n`` (n ≥ 2)."""
    return 1 << ((n - 1).bit_length() - 1)


def perfect_nodes(start: int, end: int) -> list[Node]:
    """The perfect nodes that tile the aligned range [start, end), left to right (largest first)."""
    out: list[Node] = []
    while start < end:
        size = start & -start if start else 1 << ((end - start).bit_length() - 1)
        while size > end - start:
            size >>= 1
        level = size.bit_length() - 1
        out.append((level, start >> level))
        start += size
    return out


def range_hash(nodes: Mapping[Node, bytes], start: int, end: int) -> bytes:
    """MTH(D[start:end]) of an aligned range from its perfect nodes (a right fold)."""
    if start == end:
        return EMPTY_ROOT
    parts = [nodes[n] for n in perfect_nodes(start, end)]
    acc = parts[-1]
    for part in reversed(parts[:-1]):
        acc = node_hash(part, acc)
    return acc


def inclusion_ranges(index: int, size: int) -> list[tuple[int, int]]:
    """The ranges whose hashes form PATH(index, D[size]), leaf side first (RFC 9162 §2.1.3.1)."""
    if not 0 <= index < size:
        raise ValueError(f"leaf {index} is not in a tree of size {size}")
    out: list[tuple[int, int]] = []

    def path(m: int, start: int, n: int) -> None:
        if n <= 1:
            return
        k = _split(n)
        if m < k:
            path(m, start, k)
            out.append((start + k, start + n))
        else:
            path(m - k, start + k, n - k)
            out.append((start, start + k))

    path(index, 0, size)
    return out


def consistency_ranges(first: int, second: int) -> list[tuple[int, int]]:
    """The ranges whose hashes form PROOF(first, D[second]) (RFC 9162 §2.1.4.1); empty when first is 0 or equals
    second (nothing to prove)."""
    if not 0 <= first <= second:
        raise ValueError(f"no consistency proof from size {first} to the smaller size {second}")
    out: list[tuple[int, int]] = []
    if first in (0, second):
        return out

    def subproof(m: int, start: int, n: int, whole: bool) -> None:
        if m == n:
            if not whole:
                out.append((start, start + n))
            return
        k = _split(n)
        if m <= k:
            subproof(m, start, k, whole)
            out.append((start + k, start + n))
        else:
            subproof(m - k, start + k, n - k, False)
            out.append((start, start + k))

    subproof(first, 0, second, True)
    return out


class NodeSource(Protocol):
    def nodes(self, wanted: Collection[Node]) -> Mapping[Node, bytes]:
        """The stored hashes of ``wanted`` (all of them: a missing node is an error of the store)."""
        ...


def proof_nodes(ranges: Iterable[tuple[int, int]]) -> set[Node]:
    return {n for start, end in ranges for n in perfect_nodes(start, end)}


def _hashes(source: NodeSource, ranges: Sequence[tuple[int, int]]) -> list[bytes]:
    got = source.nodes(proof_nodes(ranges))
    return [range_hash(got, start, end) for start, end in ranges]


def root(source: NodeSource, size: int) -> bytes:
    return _hashes(source, [(0, size)])[0] if size else EMPTY_ROOT


def inclusion_proof(source: NodeSource, index: int, size: int) -> list[bytes]:
    return _hashes(source, inclusion_ranges(index, size))


def consistency_proof(source: NodeSource, first: int, second: int) -> list[bytes]:
    return _hashes(source, consistency_ranges(first, second))


class MemoryNodes:
    """Every perfect node of a tree held in a dict (tests, and small trees built in memory)."""

    def __init__(self, leaves: Iterable[bytes] = ()) -> None:
        self.table: dict[Node, bytes] = {}
        self.frontier = Frontier(0, {})
        for leaf in leaves:
            self.append(leaf)

    @property
    def size(self) -> int:
        return self.frontier.size

    def append(self, data: bytes) -> None:
        for level, index, digest in self.frontier.append(leaf_hash(data)):
            self.table[(level, index)] = digest

    def nodes(self, wanted: Collection[Node]) -> Mapping[Node, bytes]:
        return {n: self.table[n] for n in wanted}


class Frontier:
    """The right edge of a tree of ``size`` leaves: for each set bit ℓ of ``size``, the hash of the perfect node
    (ℓ, (size >> ℓ) − 1). Enough to append leaves and to give the root, without the rest of the tree."""

    def __init__(self, size: int, edge: Mapping[int, bytes]) -> None:
        if set(edge) != {level for level in range(size.bit_length()) if size >> level & 1}:
            raise ValueError(f"the right edge of a tree of size {size} has the levels of its set bits")
        self.size = size
        self.edge = dict(edge)

    @staticmethod
    def nodes_of(size: int) -> list[Node]:
        """The perfect nodes on the right edge of a tree of ``size`` leaves."""
        return [(level, (size >> level) - 1) for level in range(size.bit_length()) if size >> level & 1]

    def append(self, leaf: bytes) -> list[tuple[int, int, bytes]]:
        """Add one leaf hash; returns the nodes this completes as (level, index, hash), the leaf first."""
        index, level, digest = self.size, 0, leaf
        out = [(0, index, digest)]
        while index >> level & 1:  # a right child: its left sibling is on the edge
            digest = node_hash(self.edge.pop(level), digest)
            level += 1
            out.append((level, index >> level, digest))
        self.edge[level] = digest
        self.size += 1
        return out

    def root(self) -> bytes:
        acc: bytes | None = None
        for level in sorted(self.edge):
            acc = self.edge[level] if acc is None else node_hash(self.edge[level], acc)
        return EMPTY_ROOT if acc is None else acc


def root_from_inclusion(index: int, size: int, leaf: bytes, path: Sequence[bytes]) -> bytes:
    """The root that ``path`` proves leaf hash ``leaf`` at ``index`` into (RFC 9162 §2.1.3.2, steps 1–3);
    :class:`ProofError` when the path cannot be an inclusion proof for that index and size."""
    if not 0 <= index < size:
        raise ProofError(f"leaf index {index} is not below the tree size {size}")
    fn, sn, r = index, size - 1, leaf
    for p in path:
        if sn == 0:
            raise ProofError(f"the inclusion proof has {len(path)} hashes, more than a tree of size {size} needs")
        if fn & 1 or fn == sn:
            r = node_hash(p, r)
            if not fn & 1:
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            r = node_hash(r, p)
        fn >>= 1
        sn >>= 1
    if sn != 0:
        raise ProofError(f"the inclusion proof has {len(path)} hashes, fewer than a tree of size {size} needs")
    return r


def verify_inclusion(index: int, size: int, leaf: bytes, path: Sequence[bytes], expected_root: bytes) -> None:
    """RFC 9162 §2.1.3.2; raises :class:`ProofError` unless ``path`` proves ``leaf`` into ``expected_root``."""
    if root_from_inclusion(index, size, leaf, path) != expected_root:
        raise ProofError(f"the inclusion proof of leaf {index} does not lead to the root of the tree of size {size}")


def verify_consistency(first: int, second: int, first_root: bytes, second_root: bytes,
                       path: Sequence[bytes]) -> None:
    """RFC 9162 §2.1.4.2: raises :class:`ProofError` unless ``path`` proves that the tree of size ``first`` with
    root ``first_root`` is a prefix of the tree of size ``second`` with root ``second_root``. Size 0 is a prefix
    of every tree and equal sizes need equal roots; both take an empty proof."""
    if first > second:
        raise ProofError(f"the first tree ({first}) is larger than the second ({second})")
    if first in (0, second):
        if path:
            raise ProofError("a consistency proof from an empty or an equal tree must be empty")
        if first == second and first_root != second_root:
            raise ProofError(f"two trees of size {first} with different roots: the log was rewritten")
        return
    if not path:
        raise ProofError("the consistency proof is empty")
    proof = [first_root, *path] if first & (first - 1) == 0 else list(path)
    fn, sn = first - 1, second - 1
    while fn & 1:
        fn >>= 1
        sn >>= 1
    fr = sr = proof[0]
    for c in proof[1:]:
        if sn == 0:
            raise ProofError(f"the consistency proof has more hashes than sizes {first} → {second} need")
        if fn & 1 or fn == sn:
            fr = node_hash(c, fr)
            sr = node_hash(c, sr)
            if not fn & 1:
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            sr = node_hash(sr, c)
        fn >>= 1
        sn >>= 1
    if sn != 0:
        raise ProofError(f"the consistency proof has fewer hashes than sizes {first} → {second} need")
    if fr != first_root:
        raise ProofError(f"the consistency proof does not reproduce the root of the earlier tree of size {first}: "
                         "the log was rewritten")
    if sr != second_root:
        raise ProofError(f"the consistency proof does not reproduce the root of the tree of size {second}")
