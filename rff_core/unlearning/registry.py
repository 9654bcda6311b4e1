"""Unlearning methods by name, and :func:`unlearn`, the single entry point that runs any of them.

A method module registers itself with :func:`register_method`::

    @register_method("finetune", FinetuneConfig)
    def finetune(agent, split, config, *, seed, reporter) -> MethodOutput: ...

where ``agent`` is already a private copy (:func:`clone_agent`), ``split`` the resolved D_f / D_r, ``config``
an instance of the method's frozen config dataclass and ``reporter`` the :class:`ProgressReporter` to call
once per update. :func:`unlearn` resolves the request, builds the config (defaults, overridden by a dict),
times the run and assembles the :class:`UnlearningResult`.
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from rff_core.agents.diffusion_ql import DiffusionQL
from rff_core.data.dataset import ForgetRetainSplit, TrajectoryDataset
from rff_core.unlearning.base import (
    ForgetRequest,
    ProgressCallback,
    ProgressReporter,
    UnlearningResult,
    clone_agent,
    resolve_request,
)

__all__ = [
    "MethodOutput",
    "MethodSpec",
    "available_methods",
    "build_config",
    "get_method",
    "register_method",
    "unlearn",
]

# Modules that register the built-in methods on import (loaded lazily by get_method / available_methods).
_BUILTIN_MODULES = (
    "rff_core.unlearning.rff",
    "rff_core.unlearning.retrain",
    "rff_core.unlearning.finetune",
    "rff_core.unlearning.random_reward",
    "rff_core.unlearning.trajdeleter",
    "rff_core.unlearning.erasediff",
)


@dataclass(frozen=True)
class MethodOutput:
    """What a method function returns besides the reporter's history."""

    agent: DiffusionQL
    fisher_summary: dict[str, Any] | None = None
    adjustments: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


class MethodFunction(Protocol):
    def __call__(self, agent: DiffusionQL, split: ForgetRetainSplit, config: Any, *, seed: int,
                 reporter: ProgressReporter) -> MethodOutput: ...


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: its name, its config dataclass (with ``total_gradient_steps()``) and function."""

    name: str
    config_type: type
    run: MethodFunction
    uses_forget_data: bool
    """False for methods that must never read D_f (retrain, finetune): checked by the contract tests."""


_REGISTRY: dict[str, MethodSpec] = {}


def register_method(
    name: str, config_type: type, *, uses_forget_data: bool = True
) -> Callable[[MethodFunction], MethodFunction]:
    if not dataclasses.is_dataclass(config_type) or not callable(getattr(config_type, "total_gradient_steps", None)):
        raise TypeError(f"config type of method {name!r} must be a dataclass with total_gradient_steps()")

    def decorate(fn: MethodFunction) -> MethodFunction:
        if name in _REGISTRY and _REGISTRY[name].run is not fn:
            raise ValueError(f"unlearning method {name!r} is already registered")
        _REGISTRY[name] = MethodSpec(name, config_type, fn, uses_forget_data)
        return fn

    return decorate


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:  # a real import error inside an existing method module
                raise


def available_methods() -> tuple[str, ...]:
    _load_builtins()
    return tuple(sorted(_REGISTRY))


def get_method(name: str) -> MethodSpec:
    _load_builtins()
    try:
        return _REGISTRY[name]
    except KeyError:
        valid = ", ".join(sorted(_REGISTRY))
        raise ValueError(f"unknown unlearning method {name!r}; available: {valid}") from None


def build_config(spec: MethodSpec, overrides: Mapping[str, Any] | Any | None = None) -> Any:
    """The method's config: defaults, an instance passed through, or defaults overridden by a dict."""
    if overrides is None:
        return spec.config_type()
    if isinstance(overrides, spec.config_type):
        return overrides
    if not isinstance(overrides, Mapping):
        raise TypeError(f"config for {spec.name!r} must be a {spec.config_type.__name__} or a mapping")
    known = {f.name for f in dataclasses.fields(spec.config_type)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(
            f"unknown {spec.name} config field(s): {', '.join(unknown)}; valid: {', '.join(sorted(known))}"
        )
    return spec.config_type(**overrides)


def unlearn(
    agent: DiffusionQL,
    dataset: TrajectoryDataset,
    *,
    forget_ids: Iterable[str] | None = None,
    where: Mapping[str, Any] | None = None,
    method: str = "rff",
    config: Mapping[str, Any] | Any | None = None,
    seed: int = 0,
    progress: ProgressCallback | None = None,
) -> tuple[DiffusionQL, UnlearningResult]:
    """Run ``method`` to make ``agent`` forget the trajectories named by ``forget_ids`` or ``where``.

    ``dataset`` is the data ``agent`` was trained on. ``agent`` itself is left untouched.
    """
    spec = get_method(method)
    resolved = build_config(spec, config)
    request = ForgetRequest.of(ids=forget_ids, where=where)
    split = resolve_request(dataset, request)
    reporter = ProgressReporter(spec.name, int(resolved.total_gradient_steps()), progress)
    start = time.perf_counter()
    output = spec.run(clone_agent(agent, seed=seed), split, resolved, seed=seed, reporter=reporter)
    reporter.close()
    wall = time.perf_counter() - start
    result = UnlearningResult(
        method=spec.name,
        config=dataclasses.asdict(resolved),
        request=request.to_dict(),
        forget_ids=split.forget_ids,
        num_forget_transitions=split.forget.num_transitions,
        num_retain_transitions=split.retain.num_transitions,
        gradient_steps=reporter.steps,
        wall_time_s=wall,
        phase_seconds=dict(reporter.phase_seconds),
        losses=reporter.history,
        fisher_summary=output.fisher_summary,
        adjustments=list(output.adjustments),
        extra=dict(output.extra),
    )
    return output.agent, result
