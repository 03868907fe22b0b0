"""Viscous-fluid registration (Christensen, Rabbitt & Miller 1996), in numpy/scipy.

Per iteration, on the fixed (deformed) grid, with φ(y) = y + u(y) the current map into the
moving (reference) image M and W = M∘φ the warped moving image:

1. body force   f = −(W − F) ∇W                      (the descent direction of ½∫(W − F)²)
2. velocity     v = L⁻¹ f,  L = −(μ∇² + (λ+μ)∇∇·)     (benchmarks.methods.navier: DST/DCT, sliding walls)
3. displacement ∂u/∂t = v + (Du) v                    (material derivative; φ ← φ∘(id + v dt) to first order)
   with dt so that the largest step is at most ``max_step`` voxels; whenever the mismatch grew
   over the last step, the cap on dt is halved (so steps shrink once the fit stops improving);
4. regridding   when min det(I + Du) < ``regrid_jacobian``: the map so far is kept, the moving
   image is resampled through it (from the original, not from the last resample) and u restarts at 0.

Vectors are handled in the grid's index frame (mm along index axes) and rotated back at the end.
A pyramid (coarse to fine) runs this per level.
"""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from pydantic import Field
from scipy import ndimage

from . import Params, register
from .common import field_array, field_image, normalized_pair, pyramid
from .navier import solve


class FluidParams(Params):
    iterations: int = Field(60, ge=1, le=10_000, description="iterations per pyramid level")
    levels: int = Field(3, ge=1, le=5, description="pyramid levels")
    mu: float = Field(1.0, gt=0.0, description="viscosity μ of the Navier–Lamé operator")
    lam: float = Field(1.0, ge=0.0, description="second viscosity λ (only λ/μ matters: dt is normalised)")
    max_step: float = Field(0.5, gt=0.0, le=2.0, description="largest displacement step per iteration, voxels")
    regrid_jacobian: float = Field(0.5, gt=0.0, lt=1.0, description="regrid when min det(I + Du) falls below this")
    image_sigma: float = Field(0.0, ge=0.0, le=10.0, description="Gaussian σ (voxels) pre-smoothing both images; "
                               "0 = off")


def _grad(a: np.ndarray, spacing) -> np.ndarray:
    """∂a/∂(x, y, z) of a (Z, Y, X) array, index frame, mm⁻¹: (Z, Y, X, 3)."""
    gz, gy, gx = np.gradient(a, spacing[2], spacing[1], spacing[0])
    return np.stack([gx, gy, gz], axis=-1)


def _jac(u: np.ndarray, spacing) -> np.ndarray:
    """D[..., c, a] = ∂u_c/∂x_a of a (Z, Y, X, 3) field, index frame."""
    return np.stack([_grad(u[..., c], spacing) for c in range(3)], axis=-2)


def _warp(img: np.ndarray, u: np.ndarray, spacing) -> np.ndarray:
    """img(y + u(y)), u in index-frame mm; trilinear, border values beyond the grid."""
    nz, ny, nx = img.shape
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij", sparse=True)
    coords = [zz + u[..., 2] / spacing[2], yy + u[..., 1] / spacing[1], xx + u[..., 0] / spacing[0]]
    return ndimage.map_coordinates(img, coords, order=1, mode="nearest", prefilter=False)


def compose(base: np.ndarray, inc: np.ndarray, spacing) -> np.ndarray:
    """(φ_base ∘ φ_inc) − id:  inc(y) + base(y + inc(y)), index frame."""
    return inc + np.stack([_warp(base[..., c], inc, spacing) for c in range(3)], axis=-1)


def det3(m: np.ndarray) -> np.ndarray:
    """det of (..., 3, 3)."""
    return (m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
            - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
            + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0]))


class FluidState:
    """One pyramid level of the fluid iteration (arrays in the index frame)."""

    def __init__(self, fixed: np.ndarray, moving: np.ndarray, init: np.ndarray, spacing, p: FluidParams):
        self.F, self.M, self.spacing, self.p = fixed, moving, tuple(spacing), p
        self.base = init  # the map kept at the last regridding
        self.Mcur = self._resampled()
        self.u = np.zeros_like(init)
        self.dt_cap = np.inf
        self.last_mse = np.inf
        self.regrids = 0

    def _resampled(self) -> np.ndarray:
        return _warp(self.M, self.base, self.spacing) if np.any(self.base) else self.M

    def step(self) -> float:
        """One iteration; returns the mean squared intensity difference before it."""
        sp, p = self.spacing, self.p
        W = _warp(self.Mcur, self.u, sp)
        diff = W - self.F
        mse = float(np.mean(diff * diff))
        if mse > self.last_mse:
            self.dt_cap *= 0.5
        self.last_mse = mse
        force = -diff[..., None] * _grad(W, sp)
        v = solve(force, sp, p.mu, p.lam)
        D = _jac(self.u, sp)
        if det3(D + np.eye(3)).min() < p.regrid_jacobian:
            self.regrid()
            D[...] = 0.0
        delta = v + np.einsum("...ca,...a->...c", D, v)
        peak = float(np.max(np.abs(delta / np.asarray(sp))))
        if peak > 0:
            dt = min(p.max_step / peak, self.dt_cap)
            if not np.isfinite(self.dt_cap):
                self.dt_cap = dt
            self.u += dt * delta
        return mse

    def regrid(self) -> None:
        self.base = compose(self.base, self.u, self.spacing)
        self.Mcur = self._resampled()
        self.u = np.zeros_like(self.u)
        self.last_mse = np.inf  # a new template: the next mismatch is not comparable with the last
        self.regrids += 1

    def total(self) -> np.ndarray:
        return compose(self.base, self.u, self.spacing)


@register("viscous-fluid", FluidParams, "viscous fluid (Christensen et al. 1996): Navier–Lamé inverse by "
          "DST/DCT, material-derivative update, regridding")
def viscous_fluid(reference, deformed, p: FluidParams):
    fixed, moving = normalized_pair(deformed, reference, p.image_sigma)
    info = {"regrids": [], "mse_first_last": []}

    def step(f_l: sitk.Image, m_l: sitk.Image, init: sitk.Image) -> sitk.Image:
        D = np.asarray(f_l.GetDirection()).reshape(3, 3)
        u0 = field_array(init) @ D  # physical -> index frame (rows: u_idx = Dᵀ u)
        st = FluidState(sitk.GetArrayFromImage(f_l).astype(np.float64), sitk.GetArrayFromImage(m_l).astype(np.float64),
                        u0, f_l.GetSpacing(), p)
        mse = [st.step() for _ in range(p.iterations)]
        info["regrids"].append(st.regrids)
        info["mse_first_last"].append([mse[0], mse[-1]])
        return field_image(st.total() @ D.T, f_l)

    return pyramid(fixed, moving, p.levels, step), info
