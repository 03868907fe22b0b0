"""Reference registration methods behind one interface (a registry, ann-benchmarks style).

Every method takes the reference image and the deformed image (SimpleITK, one grid) and a
pydantic parameter model, and returns a :class:`Result`: a displacement field in the
service's default ``inverse`` convention (fixed = deformed image, moving = reference image;
a SimpleITK vector image of float64 on the deformed grid whose value at y is the physical
offset in mm, LPS, from y to its match in the reference image) and the measured wall time.

    from benchmarks.methods import run
    res = run("demons", reference, deformed, {"iterations": 50})
    sitk.WriteImage(sitk.Cast(res.field, sitk.sitkVectorFloat32), "field.mha")

Optional methods (``ants-syn``, ``elastix-bspline``) import their library when run and
raise :class:`MethodUnavailable` when it is not installed (``pip install -e .[methods]``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from pydantic import BaseModel, ConfigDict


class MethodUnavailable(RuntimeError):
    """The method's library is not installed."""


class Params(BaseModel):
    """Base of every method's parameters: unknown keys are errors, not silently ignored."""
    model_config = ConfigDict(extra="forbid")


@dataclass
class Result:
    """A recovered field (inverse convention, SimpleITK vector image on the deformed grid, mm)
    with the wall time of the registration itself (``runtime_s``, not counting I/O)."""
    field: object
    runtime_s: float
    method: str
    params: dict
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class MethodSpec:
    name: str
    params: type[Params]
    fn: Callable  # fn(reference, deformed, params) -> (field, info)
    description: str
    pyramid: bool = True


REGISTRY: dict[str, MethodSpec] = {}


def register(name: str, params: type[Params], description: str, pyramid: bool = True):
    """Decorator: add ``fn(reference, deformed, params) -> (field, info)`` to the registry."""
    def deco(fn):
        REGISTRY[name] = MethodSpec(name, params, fn, description, pyramid)
        return fn
    return deco


def get(name: str) -> MethodSpec:
    """The registered method ``name`` (its parameter model, function and description); KeyError lists the known ones."""
    _load()
    if name not in REGISTRY:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name]


def names() -> list[str]:
    """Names of every registered method, sorted."""
    _load()
    return sorted(REGISTRY)


def parse_params(name: str, params: dict | Params | None = None) -> Params:
    """Validate parameters against the method's model (defaults filled in)."""
    spec = get(name)
    if isinstance(params, spec.params):
        return params
    return spec.params.model_validate(params or {})


def run(name: str, reference, deformed, params: dict | Params | None = None) -> Result:
    """Register ``reference`` (moving) onto ``deformed`` (fixed); time the registration."""
    spec = get(name)
    p = parse_params(name, params)
    t0 = time.perf_counter()
    fld, info = spec.fn(reference, deformed, p)
    runtime = time.perf_counter() - t0
    return Result(field=fld, runtime_s=runtime, method=name, params=p.model_dump(), info=info)


def _load() -> None:
    from . import demons, fluid, identity, levelset, optional  # noqa: F401  (each registers itself)


__all__ = ["MethodSpec", "MethodUnavailable", "Params", "REGISTRY", "Result", "get", "names", "parse_params",
           "register", "run"]
