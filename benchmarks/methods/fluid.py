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

Vectors are handled in the grid's index frame (mm along index axes), float32 and component-first
(3, Z, Y, X) for speed, and rotated back to the physical frame at the end.
A pyramid (coarse to fine) runs this per level.
"""
from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from pydantic import Field
from scipy import ndimage

from . import Params, register
from .common import field_array, field_image, normalized_pair, pyramid
from .navier import solve_cf


class FluidParams(Params):
    iterations: int = Field(60, ge=1, le=10_000, description="iterations per pyramid level")
    levels: int = Field(3, ge=1, le=5, description="pyramid levels")
    mu: float = Field(1.0, gt=0.0, description="viscosity μ of the Navier–Lamé operator")
    lam: float = Field(1.0, ge=0.0, description="second viscosity λ (only λ/μ matters: dt is normalised)")
    max_step: float = Field(0.5, gt=0.0, le=2.0, description="largest displacement step per iteration, voxels")
    regrid_jacobian: float = Field(0.5, gt=0.0, lt=1.0, description="regrid when min det(I + Du) falls below this")
    image_sigma: float = Field(0.0, ge=0.0, le=10.0, description="Gaussian σ (voxels) pre-smoothing both images; "
                               "0 = off")


def _grad(a: np.ndarray, spacing) -> list[np.ndarray]:
    """[∂a/∂x, ∂a/∂y, ∂a/∂z] of a (Z, Y, X) array, index frame, mm⁻¹ (central differences)."""
    gz, gy, gx = np.gradient(a, spacing[2], spacing[1], spacing[0])
    return [gx, gy, gz]


def warp(img: np.ndarray, u: np.ndarray, spacing) -> np.ndarray:
    """img(y + u(y)) with u component-first (3, Z, Y, X), index-frame mm; trilinear, border values beyond."""
    nz, ny, nx = img.shape
    dt = img.dtype
    coords = [np.arange(nz, dtype=dt)[:, None, None] + u[2] / dt.type(spacing[2]),
              np.arange(ny, dtype=dt)[None, :, None] + u[1] / dt.type(spacing[1]),
              np.arange(nx, dtype=dt)[None, None, :] + u[0] / dt.type(spacing[0])]
    return ndimage.map_coordinates(img, coords, order=1, mode="nearest", prefilter=False)


def compose(base: np.ndarray, inc: np.ndarray, spacing) -> np.ndarray:
    """(φ_base ∘ φ_inc) − id:  inc(y) + base(y + inc(y)), component-first index frame."""
    return inc + np.stack([warp(base[c], inc, spacing) for c in range(3)])


def det_i_plus(D: list[list[np.ndarray]]) -> np.ndarray:
    """det(I + D) of a 3×3 grid of arrays D[c][a]."""
    a, b, c = D[0][0] + 1, D[0][1], D[0][2]
    d, e, f = D[1][0], D[1][1] + 1, D[1][2]
    g, h, i = D[2][0], D[2][1], D[2][2] + 1
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


class FluidState:
    """One pyramid level of the fluid iteration: float32, component-first (3, Z, Y, X), index frame."""

    def __init__(self, fixed: np.ndarray, moving: np.ndarray, init: np.ndarray, spacing, p: FluidParams):
        """``init``: the starting map u (Z, Y, X, 3) in the index frame, mm."""
        self.F, self.M = np.asarray(fixed, np.float32), np.asarray(moving, np.float32)
        self.spacing, self.p = tuple(float(s) for s in spacing), p
        self.base = np.ascontiguousarray(np.moveaxis(np.asarray(init, np.float32), -1, 0))  # kept at regridding
        self.Mcur = self._resampled()
        self.u = np.zeros_like(self.base)
        self.dt_cap = np.inf
        self.last_mse = np.inf
        self.regrids = 0

    def _resampled(self) -> np.ndarray:
        return warp(self.M, self.base, self.spacing) if np.any(self.base) else self.M

    def step(self) -> float:
        """One iteration; returns the mean squared intensity difference before it."""
        sp, p = self.spacing, self.p
        W = warp(self.Mcur, self.u, sp)
        diff = W - self.F
        mse = float(np.mean(diff * diff, dtype=np.float64))
        if mse > self.last_mse:
            self.dt_cap *= 0.5
        self.last_mse = mse
        diff *= -1.0
        force = np.stack([diff * g for g in _grad(W, sp)])
        v = solve_cf(force, sp, p.mu, p.lam)
        D = [_grad(self.u[c], sp) for c in range(3)]
        if float(det_i_plus(D).min()) < p.regrid_jacobian:
            self.regrid()
            D = None
        delta = v
        if D is not None:
            for c in range(3):
                delta[c] += D[c][0] * v[0] + D[c][1] * v[1] + D[c][2] * v[2]
        peak = max(float(np.abs(delta[c]).max()) / sp[c] for c in range(3))
        if peak > 0:
            dt = min(p.max_step / peak, self.dt_cap)
            if not np.isfinite(self.dt_cap):
                self.dt_cap = dt
            self.u += np.float32(dt) * delta
        return mse

    def regrid(self) -> None:
        """Fold the current increment into the base map and resample the template: a new start."""
        self.base = compose(self.base, self.u, self.spacing)
        self.Mcur = self._resampled()
        self.u = np.zeros_like(self.u)
        self.last_mse = np.inf  # a new template: the next mismatch is not comparable with the last
        self.regrids += 1

    def total(self) -> np.ndarray:
        """The whole map so far, (Z, Y, X, 3) float64, index frame."""
        return np.moveaxis(compose(self.base, self.u, self.spacing), 0, -1).astype(np.float64)


@register("viscous-fluid", FluidParams, "viscous fluid (Christensen et al. 1996): Navier–Lamé inverse by "
          "DST/DCT, material-derivative update, regridding")
def viscous_fluid(reference, deformed, p: FluidParams):
    """Viscous-fluid registration over the pyramid; (displacement field image, info with regrids and MSE)."""
    fixed, moving = normalized_pair(deformed, reference, p.image_sigma)
    info = {"regrids": [], "mse_first_last": []}

    def step(f_l: sitk.Image, m_l: sitk.Image, init: sitk.Image) -> sitk.Image:
        D = np.asarray(f_l.GetDirection()).reshape(3, 3)
        u0 = field_array(init) @ D  # physical -> index frame (rows: u_idx = Dᵀ u)
        st = FluidState(sitk.GetArrayFromImage(f_l), sitk.GetArrayFromImage(m_l), u0, f_l.GetSpacing(), p)
        mse = [st.step() for _ in range(p.iterations)]
        info["regrids"].append(st.regrids)
        info["mse_first_last"].append([mse[0], mse[-1]])
        return field_image(st.total() @ D.T, f_l)

    return pyramid(fixed, moving, p.levels, step), info
