"""Route MuJoCo's C-level warnings into Python logging.

MuJoCo's default handler prints ``WARNING: …`` to stdout and appends to ``MUJOCO_LOG.TXT`` in the current
directory. Gymnasium's v5 cheetah model triggers one deprecation warning (``settotalmass``) every time an env
is made, which floods command output and litters working directories. :func:`route_mujoco_warnings` installs
a handler that sends every MuJoCo warning to the ``rff_core.envs.mujoco`` logger instead: compile-time
deprecation notices at DEBUG, everything else at WARNING, so nothing is lost and nothing is written to disk.
"""

from __future__ import annotations

import logging

import mujoco

__all__ = ["route_mujoco_warnings"]

_LOG = logging.getLogger("rff_core.envs.mujoco")


def _handler(message: bytes | str) -> None:
    text = message.decode(errors="replace") if isinstance(message, bytes) else str(message)
    _LOG.log(logging.DEBUG if "deprecated" in text else logging.WARNING, "MuJoCo: %s", text.strip())


def route_mujoco_warnings() -> None:
    """Install the logging handler (idempotent)."""
    if mujoco.get_mju_user_warning() is not _handler:
        mujoco.set_mju_user_warning(_handler)
