"""The ledger: what makes the audit log verifiable by someone who does not trust the service.

    merkle.py       RFC 9162 Merkle tree hashes, inclusion and consistency proofs and their verification (pure)
    tree.py         the audit log's tree in SQL: stored perfect-subtree hashes, proofs from them
    signed_note.py  C2SP signed-note with Ed25519 keys (key IDs, verifier and private key strings)
    checkpoint.py   C2SP tlog-checkpoint bodies; the service's signed checkpoint of its tree
    keys.py         the log's signing key from the settings (generated and kept for the embedded default)
    certificate.py  the verifiable certificate document and its offline verification

The hash chain (:mod:`service.audit_log`) stays the service's own integrity check; the tree over the same events,
its signed checkpoints and the certificate documents are what a third party checks, with the standard library,
``cryptography`` and an RFC 8785 (JCS) encoder in any language (docs/verify_certificate_standalone.py does it in
Python with nothing else).
"""
