"""Shared pieces of the reference methods: intensity normalisation, the image pyramid, fields.

A field here is a SimpleITK ``sitkVectorFloat64`` image on the fixed (deformed) grid, value
in mm (LPS) from each fixed point to its match in the moving (reference) image.
"""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk


def normalized_pair(fixed: sitk.Image, moving: sitk.Image, sigma_vox: float = 0.0) -> tuple[sitk.Image, sitk.Image]:
    """Both images as float32, optionally Gaussian-smoothed (σ in voxels), then shifted and scaled by the
    fixed image's mean and std (one map for both, so that intensity differences keep their meaning)."""
    f = sitk.Cast(fixed, sitk.sitkFloat32)
    m = sitk.Cast(moving, sitk.sitkFloat32)
    if sigma_vox > 0:
        f = sitk.SmoothingRecursiveGaussian(f, [sigma_vox * s for s in f.GetSpacing()])
        m = sitk.SmoothingRecursiveGaussian(m, [sigma_vox * s for s in m.GetSpacing()])
    a = sitk.GetArrayViewFromImage(f)
    mu, sd = float(a.mean()), float(a.std()) or 1.0
    return (f - mu) / sd, (m - mu) / sd


def zero_field(image: sitk.Image) -> sitk.Image:
    """A zero displacement field (vector image, float64) on ``image``'s grid."""
    z = np.zeros(sitk.GetArrayViewFromImage(image).shape + (3,), np.float64)
    out = sitk.GetImageFromArray(z, isVector=True)
    out.CopyInformation(image)
    return out


def shrink(image: sitk.Image, factor: int) -> sitk.Image:
    """Gaussian-smoothed (σ = factor/2 voxels) and shrunk by an integer factor; factor 1 is the image."""
    if factor == 1:
        return image
    sm = sitk.SmoothingRecursiveGaussian(image, [0.5 * factor * s for s in image.GetSpacing()])
    size = image.GetSize()
    return sitk.Shrink(sm, [max(1, min(factor, n // 4)) for n in size])


def resample_field(field: sitk.Image, onto: sitk.Image) -> sitk.Image:
    """A physical-unit field resampled (linear) onto another grid; outside it, the border value."""
    if field.GetSize() == onto.GetSize() and np.allclose(field.GetOrigin(), onto.GetOrigin()) \
            and np.allclose(field.GetSpacing(), onto.GetSpacing()):
        return sitk.Cast(field, sitk.sitkVectorFloat64)
    rs = sitk.ResampleImageFilter()
    rs.SetReferenceImage(onto)
    rs.SetInterpolator(sitk.sitkLinear)
    rs.SetUseNearestNeighborExtrapolator(True)
    rs.SetOutputPixelType(sitk.sitkVectorFloat64)
    return rs.Execute(field)


def pyramid(fixed: sitk.Image, moving: sitk.Image, levels: int, step) -> sitk.Image:
    """Coarse-to-fine: ``step(fixed_l, moving_l, init_field_l) -> field_l`` at shrink factors
    2^(levels-1), ..., 2, 1; each level starts from the previous field resampled onto its grid."""
    fld = None
    for lev in reversed(range(max(1, levels))):
        f_l, m_l = shrink(fixed, 2 ** lev), shrink(moving, 2 ** lev)
        init = zero_field(f_l) if fld is None else resample_field(fld, f_l)
        fld = step(f_l, m_l, init)
    return sitk.Cast(fld, sitk.sitkVectorFloat64)


def field_array(field: sitk.Image) -> np.ndarray:
    """(Z, Y, X, 3) float64 view-copy of a field image."""
    return sitk.GetArrayFromImage(field).astype(np.float64, copy=False)


def field_image(array: np.ndarray, like: sitk.Image) -> sitk.Image:
    """A (Z, Y, X, 3) array as a float64 vector image with ``like``'s geometry."""
    out = sitk.GetImageFromArray(np.asarray(array, np.float64), isVector=True)
    out.CopyInformation(like)
    return out
