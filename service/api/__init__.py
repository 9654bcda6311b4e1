"""The HTTP API of the unlearning service (FastAPI): :func:`create_app` builds it (see :mod:`service.api.app`)."""

from service.api.app import create_app

__all__ = ["create_app"]
