"""Erasure: what it takes for a trajectory to be gone — request lifecycle, "where is this ID", purge planning, and
the repair of dataset lineages that older releases forked (:mod:`service.erasure.repair`)."""
