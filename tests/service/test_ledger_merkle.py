"""The ledger's pure parts against published vectors and brute force: RFC 9162 Merkle hashes and proofs (the
service's and the standalone verifier's), C2SP signed notes and checkpoints, and the standalone verifier's RFC 8785
encoder against the ``rfc8785`` package."""

from __future__ import annotations

import base64
import hashlib
import importlib.util
import json
from pathlib import Path
from types import ModuleType

import pytest
import rfc8785
from hypothesis import given, settings
from hypothesis import strategies as st

from service.ledger import merkle
from service.ledger.checkpoint import Checkpoint, CheckpointError, open_checkpoint
from service.ledger.signed_note import BadSignature, NoSignature, NoteError, Signer, Verifier, key_id, open_note

ROOT = Path(__file__).resolve().parents[2]
STANDALONE = ROOT / "docs" / "verify_certificate_standalone.py"

# Certificate Transparency's reference test data (google/certificate-transparency, python/ct/crypto/merkle_test.py,
# lifted there from the C++ branch): eight leaf inputs, the roots of their prefixes, and proofs.
CT_LEAVES = [bytes.fromhex(h) for h in ("", "00", "10", "2021", "3031", "40414243", "5051525354555657",
                                        "606162636465666768696a6b6c6d6e6f")]
CT_ROOTS = ["6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
            "fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125",
            "aeb6bcfe274b70a14fb067a5e5578264db0fa9b51af5e0ba159158f329e06e77",
            "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7",
            "4e3bbb1f7b478dcfe71fb631631519a3bca12c9aefca1612bfce4c13a86264d4",
            "76e67dadbcdf1e10e1b74ddc608abd2f98dfb16fbce75277b5232a127f2087ef",
            "ddb89be403809e325750d3d263cd78929c2942b7942a34b77e122c9594a74c8c",
            "5dc9da79a70659a9ad559cb701ded9a2ab9d823aad2f4960cfe370eff4604328"]
CT_INCLUSION_0_OF_8 = ["96a296d224f285c67bee93c30f8a309157f0daa35dc5b87e410b78630a09cfc7",
                       "5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
                       "6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4"]
CT_CONSISTENCY = [
    (1, 8, CT_INCLUSION_0_OF_8),
    (6, 8, ["0ebc5d3437fbe2db158b9f126a1d118e308181031d0a949f8dededebc558ef6a",
            "ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0",
            "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7"]),
    (2, 5, ["5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
            "bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b"]),
]
# The same file's inclusion proof of a real CT log entry: leaf 848049 of a tree of 3,630,887.
CT_LOG_LEAF = "7a395c866d5ecdb0cccb623e011dbc392cd348d1d1d72776174e127a24b09c78"
CT_LOG_ROOT = "78316a05c9bcf14a3a4548f5b854a9adfcd46a4c034401b3ce7eb7ac2f1d0ecb"
CT_LOG_PATH = [
    "1a208aeebcd1b39fe2de247ee8db9454e1e93a312d206b87f6ca9cc6ec6f1ddd",
    "0a1b78b383f580856f433c01a5741e160d451c185910027f6cc9f828687a40c4",
    "3d1745789bc63f2da15850de1c12a5bf46ed81e1cc90f086148b1662e79aab3d",
    "9095b61e14d8990acf390905621e62b1714fb8e399fbb71de5510e0aef45affe",
    "0a332b91b8fab564e6afd1dd452449e04619b18accc0ff9aa8393cd4928451f2",
    "2336f0181d264aed6d8f3a6507ca14a8d3b3c3a23791ac263e845d208c1ee330",
    "b4ce56e300590500360c146c6452edbede25d4ed83919278749ee5dbe178e048",
    "933f6ddc848ea562e4f9c5cfb5f176941301dad0c6fdb9d1fbbe34fac1be6966",
    "b95a6222958a86f74c030be27c44f57dbe313e5e7c7f4ffb98bcbd3a03bb52f2",
    "daeeb3ce5923defd0faeb8e0c210b753b85b809445d7d3d3cd537a9aabaa9c45",
    "7fadd0a13e9138a2aa6c3fdec4e2275af233b94812784f66bcca9aa8e989f2bc",
    "1864e6ba3e32878610546539734fb5eeae2529991f130c575c73a7e25a2a7c56",
    "12842d1202b1dc6828a17ab253c02e7ce9409b5192430feba44189f39cc02d66",
    "29af64b16fa3053c13d02ac63aa75b23aa468506e44c3a2315edc85d2dc22b11",
    "b527b99934a0bd9edd154e449b0502e2c499bba783f3bc3dfe23364b6b532009",
    "4584db8ae8e351ace08e01f306378a92bfd43611714814f3d834a2842d69faa8",
    "86a9a41573b0d6e4292f01e93243d6cc65b30f06606fc6fa57390e7e90ed580f",
    "a88b98fbe84d4c6aae8db9d1605dfac059d9f03fe0fcb0d5dff1295dacba09e6",
    "06326dc617a6d1f7021dc536026dbfd5fffc6f7c5531d48ef6ccd1ed1569f2a1",
    "f41fe8fdc3a2e4e8345e30216e7ebecffee26ff266eeced208a6c2a3cf08f960",
    "40cf5bde8abb76983f3e98ba97aa36240402975674e120f234b3448911090f8d",
    "b3222dc8658538079883d980d7fdc2bef9285344ea34338968f736b04aeb387a",
]

# golang.org/x/mod/sumdb/note's test key and its signed note (also the C2SP signed-note example).
GO_PRIVATE = "PRIVATE+KEY+PeterNeumann+c74f20a3+AYEKFALVFGyNhPJEMzD1QIDr+Y7hfZx09iUvxdXHKDFz"
GO_VERIFIER = "PeterNeumann+c74f20a3+ARpc2QcUPDhMQegwxbzhKqiBfsVkmqq/LDE4izWy10TW"
GO_TEXT = "If you think cryptography is the answer to your problem,\nthen you don't know what your problem is.\n"
GO_NOTE = (GO_TEXT + "\n\u2014 PeterNeumann x08go/ZJkuBS9UG/SffcvIAQxVBtiFupLLr8pAcElZInNIuGUgYN1FFYC2pZSNXgKvqfqdngo"
           "tpRZb6KE6RyyBwJnAM=\n")


def standalone() -> ModuleType:
    spec = importlib.util.spec_from_file_location("verify_standalone", STANDALONE)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def mth(leaves: list[bytes]) -> bytes:
    """RFC 9162 §2.1.1 as written: split the list."""
    if not leaves:
        return hashlib.sha256(b"").digest()
    if len(leaves) == 1:
        return hashlib.sha256(b"\x00" + leaves[0]).digest()
    k = 1
    while 2 * k < len(leaves):
        k *= 2
    return hashlib.sha256(b"\x01" + mth(leaves[:k]) + mth(leaves[k:])).digest()


def _hex(values: list[str]) -> list[bytes]:
    return [bytes.fromhex(v) for v in values]


def test_certificate_transparency_vectors() -> None:
    tree = merkle.MemoryNodes(CT_LEAVES)
    assert merkle.root(tree, 0) == merkle.EMPTY_ROOT == hashlib.sha256(b"").digest()
    assert [merkle.root(tree, n).hex() for n in range(1, 9)] == CT_ROOTS
    assert [p.hex() for p in merkle.inclusion_proof(tree, 0, 8)] == CT_INCLUSION_0_OF_8
    for first, second, proof in CT_CONSISTENCY:
        assert [p.hex() for p in merkle.consistency_proof(tree, first, second)] == proof
        merkle.verify_consistency(first, second, bytes.fromhex(CT_ROOTS[first - 1]),
                                  bytes.fromhex(CT_ROOTS[second - 1]), _hex(proof))
        assert standalone().consistent(first, second, bytes.fromhex(CT_ROOTS[first - 1]),
                                       bytes.fromhex(CT_ROOTS[second - 1]), _hex(proof))
    # the RFC's own verifier on a real log's proof: leaf 848049 of 3,630,887 (22 hashes)
    merkle.verify_inclusion(848049, 3630887, bytes.fromhex(CT_LOG_LEAF), _hex(CT_LOG_PATH), bytes.fromhex(CT_LOG_ROOT))
    assert standalone().inclusion_root(848049, 3630887, bytes.fromhex(CT_LOG_LEAF),
                                       _hex(CT_LOG_PATH)) == bytes.fromhex(CT_LOG_ROOT)
    with pytest.raises(merkle.ProofError):
        merkle.verify_inclusion(848050, 3630887, bytes.fromhex(CT_LOG_LEAF), _hex(CT_LOG_PATH),
                                bytes.fromhex(CT_LOG_ROOT))
    with pytest.raises(merkle.ProofError, match="fewer hashes"):  # CT's "proof too short" case
        merkle.verify_consistency(6, 8, bytes.fromhex(CT_ROOTS[5]), bytes.fromhex(CT_ROOTS[7]),
                                  _hex(CT_CONSISTENCY[1][2][:2]))


def test_every_proof_of_every_tree_up_to_40_leaves_against_brute_force() -> None:
    """Proofs from the stored perfect nodes verify with the RFC's algorithms (both implementations) for every leaf
    and every pair of sizes up to 40, and every single-bit change to a proof, a leaf or a root is refused."""
    verifier = standalone()
    leaves = [f"entry-{i}".encode() for i in range(40)]
    tree = merkle.MemoryNodes()
    for n in range(1, 41):
        tree.append(leaves[n - 1])
        root = mth(leaves[:n])
        assert merkle.root(tree, n) == root == tree.frontier.root()
        bound = 2 * (n - 1).bit_length()  # 2⌈log₂ n⌉ stored nodes read per proof (the module's claim)
        for i in range(n):
            leaf = merkle.leaf_hash(leaves[i])
            proof = merkle.inclusion_proof(tree, i, n)
            assert len(merkle.proof_nodes(merkle.inclusion_ranges(i, n))) <= bound
            merkle.verify_inclusion(i, n, leaf, proof, root)
            assert verifier.inclusion_root(i, n, leaf, proof) == root
            for bad in _one_changed(proof):
                with pytest.raises(merkle.ProofError):
                    merkle.verify_inclusion(i, n, leaf, bad, root)
                assert verifier.inclusion_root(i, n, leaf, bad) != root
            with pytest.raises(merkle.ProofError):
                merkle.verify_inclusion(i, n, merkle.leaf_hash(leaves[i] + b"!"), proof, root)
            if n > 1:
                with pytest.raises(merkle.ProofError):
                    merkle.verify_inclusion((i + 1) % n, n, leaf, proof, root)
        for m in range(0, n + 1):
            proof = merkle.consistency_proof(tree, m, n)
            assert len(merkle.proof_nodes(merkle.consistency_ranges(m, n))) <= bound
            old = mth(leaves[:m])
            merkle.verify_consistency(m, n, old, root, proof)
            assert verifier.consistent(m, n, old, root, proof)
            if 0 < m < n:
                rewritten = mth([b"rewritten", *leaves[1:m]])  # an older tree whose first entry was changed
                with pytest.raises(merkle.ProofError, match="does not reproduce the root"):
                    merkle.verify_consistency(m, n, rewritten, root, proof)
                assert not verifier.consistent(m, n, rewritten, root, proof)
                for bad in _one_changed(proof):
                    with pytest.raises(merkle.ProofError):
                        merkle.verify_consistency(m, n, old, root, bad)
                    assert not verifier.consistent(m, n, old, root, bad)
                with pytest.raises(merkle.ProofError):
                    merkle.verify_consistency(m, n, old, root, proof[:-1])


def _one_changed(proof: list[bytes]) -> list[list[bytes]]:
    return [[*proof[:i], bytes([p[0] ^ 1]) + p[1:], *proof[i + 1:]] for i, p in enumerate(proof)]


def test_frontier_refuses_an_edge_that_is_not_the_size_s() -> None:
    with pytest.raises(ValueError, match="set bits"):
        merkle.Frontier(5, {0: b"x" * 32})
    assert merkle.Frontier.nodes_of(13) == [(0, 12), (2, 2), (3, 0)]  # 13 = 8 + 4 + 1


def test_signed_note_matches_go_sumdb_note() -> None:
    signer = Signer.parse(GO_PRIVATE)
    assert str(signer.verifier) == GO_VERIFIER
    assert signer.private_key_string() == GO_PRIVATE
    assert signer.sign(GO_TEXT) == GO_NOTE
    verifier = Verifier.parse(GO_VERIFIER)
    assert key_id("PeterNeumann", verifier.public_key).hex() == "c74f20a3"
    assert open_note(GO_NOTE, verifier) == GO_TEXT
    tampered = GO_NOTE.replace("problem is", "problem was")
    with pytest.raises(BadSignature):
        open_note(tampered, verifier)
    with pytest.raises(NoSignature, match="not signed by PeterNeumann"):
        open_note(Signer.generate("PeterNeumann").sign(GO_TEXT), verifier)  # same name, another key
    with pytest.raises(NoteError, match="does not match"):
        Verifier.parse(GO_VERIFIER.replace("c74f20a3", "c74f20a4"))


def test_checkpoint_round_trip_and_refusals() -> None:
    signer = Signer.generate("rff.example/audit-log")
    cp = Checkpoint("rff.example/audit-log", 42, bytes(range(32)))
    note = cp.sign(signer)
    assert note.startswith(f"rff.example/audit-log\n42\n{base64.b64encode(bytes(range(32))).decode()}\n\n\u2014 ")
    assert open_checkpoint(note, signer.verifier, origin="rff.example/audit-log") == cp
    with pytest.raises(CheckpointError, match="not 'other'"):
        open_checkpoint(note, signer.verifier, origin="other")
    with pytest.raises(CheckpointError):
        open_checkpoint(signer.sign("origin\n042\nAAAA\n"), signer.verifier)
    key = standalone().parse_verifier_key(str(signer.verifier))
    assert standalone().open_checkpoint(note, key) == ("rff.example/audit-log", 42, bytes(range(32)))


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53) + 1, 2**53 - 1)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@settings(max_examples=400, deadline=None)
@given(_JSON)
def test_standalone_jcs_matches_the_rfc8785_package(value: object) -> None:
    assert standalone().jcs(value) == rfc8785.dumps(value)


@pytest.mark.parametrize("number, text", [
    (0.0, "0"), (-0.0, "0"), (1.0, "1"), (1e21, "1e+21"), (1e20, "100000000000000000000"), (1e-7, "1e-7"),
    (1e-6, "0.000001"), (123.456, "123.456"), (-1.5e-10, "-1.5e-10"), (5e-324, "5e-324"),
    (1.7976931348623157e308, "1.7976931348623157e+308"), (0.1 + 0.2, "0.30000000000000004"),
    (2**53 - 1, "9007199254740991")])
def test_standalone_jcs_numbers_as_rfc8785_appendix_b(number: float, text: str) -> None:
    assert standalone().jcs(number).decode() == text == rfc8785.dumps(number).decode()


def test_standalone_jcs_orders_keys_by_utf16_code_units() -> None:
    # RFC 8785 §3.2.3 sorts keys by UTF-16 code units, where the emoji (surrogates 0xd83d 0xde00) comes before
    # U+FB33, unlike an ordering by code points.
    value = {"\ufb33": 1, "\U0001f600": 2, "\u20ac": 3, "\r": 4, "1": 5}
    assert standalone().jcs(value) == rfc8785.dumps(value)
    assert list(json.loads(standalone().jcs(value))) == ["\r", "1", "\u20ac", "\U0001f600", "\ufb33"]
