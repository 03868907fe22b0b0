"""Level-set motion (SimpleITK ``LevelSetMotionRegistrationFilter``, the ITK method the paper used).

With ITK's defaults (no field smoothing) the field folds; ``sigma`` > 0 turns on
``SetSmoothDisplacementField`` with that σ (voxels of each pyramid level).
"""
from __future__ import annotations

import SimpleITK as sitk
from pydantic import Field

from . import Params, register
from .common import normalized_pair, pyramid


class LevelSetParams(Params):
    iterations: int = Field(60, ge=1, le=10_000, description="iterations per pyramid level")
    levels: int = Field(3, ge=1, le=5, description="pyramid levels")
    sigma: float = Field(1.5, ge=0.0, le=20.0, description="σ (voxels) smoothing the field; 0 = ITK default (off)")
    gradient_sigma: float = Field(1.0, gt=0.0, le=20.0, description="σ (voxels) of the image-gradient smoothing")
    alpha: float = Field(0.1, gt=0.0, description="ITK Alpha: regularises the step where the gradient is small")
    image_sigma: float = Field(0.0, ge=0.0, le=10.0, description="Gaussian σ (voxels) pre-smoothing both images; "
                               "0 = off")


@register("level-set", LevelSetParams, "level-set motion (SimpleITK LevelSetMotionRegistrationFilter)")
def level_set(reference, deformed, p: LevelSetParams):
    """Level-set motion over the pyramid; (displacement field image, info with final metrics)."""
    fixed, moving = normalized_pair(deformed, reference, p.image_sigma)
    filt = sitk.LevelSetMotionRegistrationFilter()
    filt.SetNumberOfIterations(p.iterations)
    filt.SetGradientSmoothingStandardDeviations(p.gradient_sigma)
    filt.SetAlpha(p.alpha)
    filt.SetSmoothDisplacementField(p.sigma > 0)
    if p.sigma > 0:
        filt.SetStandardDeviations(p.sigma)
    metrics = []

    def step(f_l, m_l, init):
        out = filt.Execute(f_l, m_l, init)
        metrics.append(filt.GetMetric())
        return out

    return pyramid(fixed, moving, p.levels, step), {"final_metric_per_level": metrics}
