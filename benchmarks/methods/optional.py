"""The tools researchers compare against, as optional extras (``pip install -e .[methods]``).

- ``ants-syn``: ANTsPy SyN. ANTsPy's default ``reg_iterations=(40, 20, 0)`` does no iteration at
  full resolution; the defaults here are (100, 70, 50) with the CC metric.
- ``elastix-bspline``: itk-elastix B-spline (``GetDefaultParameterMap("bspline")`` with the grid
  spacing, resolutions and iterations exposed).

Both run with fixed = deformed image and moving = reference image; ANTs' composed forward warp
and elastix's ``deformationField`` are then already the ``inverse`` convention, in LPS mm.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np
import SimpleITK as sitk
from pydantic import Field

from . import MethodUnavailable, Params, register
from .common import field_image


class AntsParams(Params):
    transform: str = Field("SyN", pattern=r"^(SyN|SyNOnly|SyNCC|ElasticSyN)$", description="ANTs type_of_transform")
    metric: str = Field("CC", pattern=r"^(CC|mattes|meansquares|demons)$", description="syn_metric")
    radius: int = Field(4, ge=1, le=10, description="syn_sampling (CC radius, voxels)")
    reg_iterations: tuple[int, ...] = Field((100, 70, 50), description="iterations per level, coarse to fine")
    grad_step: float = Field(0.2, gt=0.0, le=1.0)
    flow_sigma: float = Field(3.0, ge=0.0, description="update-field smoothing (voxels)")
    total_sigma: float = Field(0.0, ge=0.0, description="total-field smoothing (voxels)")


class ElastixParams(Params):
    grid_spacing_mm: float = Field(16.0, gt=0.0, description="FinalGridSpacingInPhysicalUnits")
    resolutions: int = Field(3, ge=1, le=6, description="NumberOfResolutions")
    iterations: int = Field(500, ge=1, description="MaximumNumberOfIterations per resolution")
    metric: str = Field("AdvancedMeanSquares", description="Metric (AdvancedMeanSquares suits one modality)")


def _to_ants(img: sitk.Image):
    import ants
    a = ants.from_numpy(sitk.GetArrayFromImage(img).astype(np.float32).transpose(2, 1, 0),
                        origin=img.GetOrigin(), spacing=img.GetSpacing(),
                        direction=np.asarray(img.GetDirection()).reshape(3, 3))
    return a


@register("ants-syn", AntsParams, "ANTsPy SyN (antspyx), CC, reg_iterations (100, 70, 50)")
def ants_syn(reference, deformed, p: AntsParams):
    """ANTsPy SyN; (displacement field image on the deformed grid, info); MethodUnavailable without antspyx."""
    try:
        import ants
    except ImportError as exc:
        raise MethodUnavailable("ants-syn needs antspyx: pip install -e '.[methods]'") from exc
    fixed, moving = _to_ants(deformed), _to_ants(reference)
    reg = ants.registration(fixed, moving, type_of_transform=p.transform, syn_metric=p.metric,
                            syn_sampling=p.radius, reg_iterations=tuple(p.reg_iterations), grad_step=p.grad_step,
                            flow_sigma=p.flow_sigma, total_sigma=p.total_sigma, verbose=False)
    with tempfile.TemporaryDirectory() as tmp:
        out = ants.apply_transforms(fixed, moving, reg["fwdtransforms"], compose=os.path.join(tmp, "comp"))
        fld = sitk.ReadImage(out, sitk.sitkVectorFloat64)
    arr = sitk.GetArrayFromImage(fld)
    return field_image(arr, deformed), {"fwdtransforms": len(reg["fwdtransforms"])}


@register("elastix-bspline", ElastixParams, "itk-elastix B-spline, grid spacing / resolutions / iterations exposed")
def elastix_bspline(reference, deformed, p: ElastixParams):
    """elastix B-spline; (displacement field image on the deformed grid, {}); MethodUnavailable without itk-elastix."""
    try:
        import itk
    except ImportError as exc:
        raise MethodUnavailable("elastix-bspline needs itk-elastix: pip install -e '.[methods]'") from exc
    fixed = itk.image_from_array(sitk.GetArrayFromImage(deformed).astype(np.float32))
    moving = itk.image_from_array(sitk.GetArrayFromImage(reference).astype(np.float32))
    for img, src in ((fixed, deformed), (moving, reference)):
        img.SetOrigin(src.GetOrigin())
        img.SetSpacing(src.GetSpacing())
        img.SetDirection(itk.matrix_from_array(np.asarray(src.GetDirection()).reshape(3, 3)))
    pobj = itk.ParameterObject.New()
    pm = pobj.GetDefaultParameterMap("bspline", p.resolutions, p.grid_spacing_mm)
    pm["MaximumNumberOfIterations"] = [str(p.iterations)]
    pm["Metric"] = [p.metric]
    pobj.AddParameterMap(pm)
    with tempfile.TemporaryDirectory(prefix="elastix-") as tmp:  # elastix/transformix write files: not in cwd
        _, tp = itk.elastix_registration_method(fixed, moving, parameter_object=pobj, log_to_console=False,
                                                output_directory=tmp)
        dfield = itk.transformix_deformation_field(moving, tp, output_directory=tmp)
        arr = np.asarray(itk.array_from_image(dfield), dtype=np.float64)
    return field_image(arr, deformed), {}
