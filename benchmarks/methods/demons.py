"""SimpleITK Demons family (Thirion's demons and the variants SimpleITK offers).

- ``demons``: ``DemonsRegistrationFilter``, Gaussian smoothing of the displacement field.
- ``diffeomorphic-demons``: ``DiffeomorphicDemonsRegistrationFilter`` (Vercauteren et al.).
- ``symmetric-demons``: ``SymmetricForcesDemonsRegistrationFilter``.
- ``fluid-like-demons``: ``DemonsRegistrationFilter`` with ``SetSmoothUpdateField(True)``: the
  *update* is smoothed (a fluid-like regulariser), not the field. A cheap stand-in for a fluid
  model, named as such; the genuine viscous fluid is ``viscous-fluid`` (benchmarks.methods.fluid).

Smoothing σ are in voxels of each pyramid level (ITK's PDE filters smooth in index space).
Fixed = deformed image, moving = reference image, so the output is the ``inverse`` field.
"""
from __future__ import annotations

import SimpleITK as sitk
from pydantic import Field

from . import Params, register
from .common import normalized_pair, pyramid


class DemonsParams(Params):
    iterations: int = Field(60, ge=1, le=10_000, description="iterations per pyramid level")
    levels: int = Field(3, ge=1, le=5, description="pyramid levels (shrink factors 2^(levels-1) .. 1)")
    sigma: float = Field(1.5, ge=0.0, le=20.0, description="Gaussian σ (voxels) smoothing the displacement field")
    update_sigma: float = Field(0.0, ge=0.0, le=20.0, description="Gaussian σ (voxels) smoothing each update; 0 = off")
    image_sigma: float = Field(1.0, ge=0.0, le=10.0, description="Gaussian σ (voxels) pre-smoothing both images; "
                               "0 = off (demons fits image noise otherwise)")
    max_step_mm: float = Field(2.0, gt=0.0, le=50.0,
                               description="largest update step (diffeomorphic variant only), mm")


class FluidLikeParams(Params):
    iterations: int = Field(60, ge=1, le=10_000, description="iterations per pyramid level")
    levels: int = Field(3, ge=1, le=5, description="pyramid levels")
    update_sigma: float = Field(3.0, gt=0.0, le=20.0, description="Gaussian σ (voxels) smoothing each update")
    sigma: float = Field(0.0, ge=0.0, le=20.0, description="extra σ (voxels) smoothing the field; 0 = off (fluid-like)")
    image_sigma: float = Field(0.0, ge=0.0, le=10.0, description="Gaussian σ (voxels) pre-smoothing both images; "
                               "0 = off")


def _filter(kind: str, p) -> object:
    f = {"demons": sitk.DemonsRegistrationFilter, "diffeomorphic": sitk.DiffeomorphicDemonsRegistrationFilter,
         "symmetric": sitk.SymmetricForcesDemonsRegistrationFilter}[kind]()
    f.SetNumberOfIterations(p.iterations)
    f.SetSmoothDisplacementField(p.sigma > 0)
    if p.sigma > 0:
        f.SetStandardDeviations(p.sigma)
    f.SetSmoothUpdateField(p.update_sigma > 0)
    if p.update_sigma > 0:
        f.SetUpdateFieldStandardDeviations(p.update_sigma)
    if kind == "diffeomorphic":
        f.SetMaximumUpdateStepLength(p.max_step_mm)
    return f


def _run(kind: str, reference, deformed, p):
    fixed, moving = normalized_pair(deformed, reference, p.image_sigma)
    filt = _filter(kind, p)
    metrics = []

    def step(f_l, m_l, init):
        out = filt.Execute(f_l, m_l, init)
        metrics.append(filt.GetMetric())
        return out

    return pyramid(fixed, moving, p.levels, step), {"final_metric_per_level": metrics}


@register("demons", DemonsParams, "Thirion's demons (SimpleITK DemonsRegistrationFilter), field smoothed by σ")
def demons(reference, deformed, p: DemonsParams):
    """Thirion's demons over the pyramid; (displacement field image on the deformed grid, info)."""
    return _run("demons", reference, deformed, p)


@register("diffeomorphic-demons", DemonsParams, "diffeomorphic demons (SimpleITK), field smoothed by σ")
def diffeomorphic_demons(reference, deformed, p: DemonsParams):
    """Diffeomorphic demons over the pyramid; (displacement field image, info)."""
    return _run("diffeomorphic", reference, deformed, p)


@register("symmetric-demons", DemonsParams, "symmetric-forces demons (SimpleITK), field smoothed by σ")
def symmetric_demons(reference, deformed, p: DemonsParams):
    """Symmetric-forces demons over the pyramid; (displacement field image, info)."""
    return _run("symmetric", reference, deformed, p)


@register("fluid-like-demons", FluidLikeParams,
          "fluid-like demons: SimpleITK demons with SetSmoothUpdateField(True) (update smoothed, not the field); "
          "not a viscous-fluid model")
def fluid_like_demons(reference, deformed, p: FluidLikeParams):
    """Demons with the update field smoothed (SetSmoothUpdateField); (displacement field image, info)."""
    return _run("demons", reference, deformed, p)
