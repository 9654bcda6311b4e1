"""JSON helpers shared by the audit reports.

Reports are frozen dataclasses; their ``to_dict()`` goes through :func:`to_jsonable`, which turns
dataclasses into dicts, tuples into lists, numpy scalars into Python numbers and **non-finite floats into
``None``** (an outlier statistic is +inf when the null spread is zero; strict JSON has no infinity), so
``json.dumps(report.to_dict(), allow_nan=False)`` always succeeds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["positive_rate", "to_jsonable"]


def to_jsonable(value: Any) -> Any:
    """A JSON-ready copy of ``value`` (see the module docstring)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [to_jsonable(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        return number if math.isfinite(number) else None
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"cannot put a {type(value).__name__} into an audit report")


def positive_rate(flags: Iterable[bool]) -> float | None:
    """Fraction of ``True`` (None for an empty group)."""
    values = [bool(f) for f in flags]
    return sum(values) / len(values) if values else None
