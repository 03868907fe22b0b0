"""Image grid geometry in ITK/DICOM LPS physical coordinates (mm).

Arrays follow SimpleITK's ``GetArrayFromImage``: a scalar volume is (Z, Y, X) and a
vector field is (Z, Y, X, 3) whose last axis holds physical components (x, y, z).
A continuous index is (i, j, k) = (x, y, z) order, as ITK uses it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Grid:
    size: tuple[int, int, int]  # (X, Y, Z), as SimpleITK GetSize()
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: tuple[float, ...] = field(default=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(int(s) for s in self.size))
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        object.__setattr__(self, "origin", tuple(float(s) for s in self.origin))
        object.__setattr__(self, "direction", tuple(float(s) for s in np.ravel(self.direction)))
        if len(self.size) != 3 or len(self.spacing) != 3 or len(self.origin) != 3 or len(self.direction) != 9:
            raise ValueError("Grid needs 3 sizes, 3 spacings, 3 origin coordinates and a 3x3 direction")
        if min(self.size) < 1 or min(self.spacing) <= 0:
            raise ValueError(f"Grid size must be >= 1 and spacing > 0, got size={self.size} spacing={self.spacing}")
        d = self.direction_matrix
        if not np.allclose(d.T @ d, np.eye(3), atol=1e-6):
            raise ValueError(f"Grid direction must be orthonormal, got {self.direction}")

    # -- shapes ------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape (Z, Y, X)."""
        return (self.size[2], self.size[1], self.size[0])

    @property
    def n_voxels(self) -> int:
        """Number of voxels, the product of ``size``."""
        return int(np.prod(self.size))

    @property
    def direction_matrix(self) -> np.ndarray:
        """The direction cosines as a (3, 3) matrix."""
        return np.asarray(self.direction, dtype=np.float64).reshape(3, 3)

    @property
    def index_to_physical_matrix(self) -> np.ndarray:
        """A with p = origin + A @ idx, idx = (i, j, k)."""
        return self.direction_matrix @ np.diag(self.spacing)

    # -- transforms ----------------------------------------------------------
    def index_to_physical(self, idx: np.ndarray) -> np.ndarray:
        """Continuous indices (..., 3) in (i, j, k) order -> physical points (..., 3)."""
        idx = np.asarray(idx, dtype=np.float64)
        return idx @ self.index_to_physical_matrix.T + np.asarray(self.origin)

    def physical_to_index(self, points: np.ndarray) -> np.ndarray:
        """Physical points (..., 3) -> continuous indices (..., 3) in (i, j, k) order."""
        points = np.asarray(points, dtype=np.float64)
        inv = np.linalg.inv(self.index_to_physical_matrix)
        return (points - np.asarray(self.origin)) @ inv.T

    def voxel_centers(self, dtype=np.float64) -> np.ndarray:
        """Physical coordinates of every voxel, shape (Z, Y, X, 3)."""
        A = self.index_to_physical_matrix
        nz, ny, nx = self.shape
        out = np.empty(self.shape + (3,), dtype=dtype)
        out[...] = np.asarray(self.origin)
        out += (np.arange(nx)[:, None] * A[:, 0])[None, None, :, :]
        out += (np.arange(ny)[:, None] * A[:, 1])[None, :, None, :]
        out += (np.arange(nz)[:, None] * A[:, 2])[:, None, None, :]
        return out

    def displaced_coordinates(self, displacement: np.ndarray) -> np.ndarray:
        """Array coordinates (3, Z, Y, X) in (k, j, i) order of x + d(x) for every voxel x.

        Works in index space (idx(x) + A⁻¹ d), which is exact and avoids materialising
        physical coordinates; used by every "sample at x + field(x)" on one grid.
        """
        if displacement.shape != self.shape + (3,):
            raise ValueError(f"displacement has shape {displacement.shape}, expected {self.shape + (3,)}")
        inv = np.linalg.inv(self.index_to_physical_matrix)
        coords = np.empty((3,) + self.shape, dtype=np.float64)
        for axis, comp in ((0, 2), (1, 1), (2, 0)):  # array axis (k, j, i) <- index component
            c = coords[axis]
            c[...] = 0.0
            for j in range(3):
                if inv[comp, j] != 0.0:
                    c += displacement[..., j] * inv[comp, j]
            shape = [1, 1, 1]
            shape[axis] = self.shape[axis]
            c += np.arange(self.shape[axis], dtype=np.float64).reshape(shape)
        return coords

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned physical bounding box of the voxel centres."""
        corners = np.array([[a, b, c] for a in (0, self.size[0] - 1)
                            for b in (0, self.size[1] - 1) for c in (0, self.size[2] - 1)], dtype=float)
        pts = self.index_to_physical(corners)
        return pts.min(axis=0), pts.max(axis=0)

    # -- comparison and serialisation ----------------------------------------
    def mismatch(self, other: "Grid", atol: float = 1e-4) -> list[str]:
        """Human-readable differences between two grids (empty when they agree)."""
        out = []
        if self.size != other.size:
            out.append(f"size (X,Y,Z) is {other.size}, expected {self.size}")
        if not np.allclose(self.spacing, other.spacing, atol=atol, rtol=1e-5):
            out.append(f"spacing is {_fmt(other.spacing)} mm, expected {_fmt(self.spacing)} mm")
        if not np.allclose(self.origin, other.origin, atol=max(atol, 1e-3 * min(self.spacing))):
            out.append(f"origin is {_fmt(other.origin)} mm, expected {_fmt(self.origin)} mm")
        if not np.allclose(self.direction, other.direction, atol=1e-4):
            out.append(f"direction is {_fmt(other.direction)}, expected {_fmt(self.direction)}")
        return out

    def to_dict(self) -> dict:
        """The grid as a JSON-ready dict: size, spacing (mm), origin (mm), direction."""
        return {"size": list(self.size), "spacing": list(self.spacing),
                "origin": list(self.origin), "direction": list(self.direction)}

    @classmethod
    def from_dict(cls, d: dict) -> "Grid":
        """A Grid from the dict written by ``to_dict``."""
        return cls(size=d["size"], spacing=d["spacing"], origin=d["origin"], direction=d["direction"])

    def to_json(self) -> str:
        """The grid as a JSON string (see ``to_dict``)."""
        return json.dumps(self.to_dict())

    # -- SimpleITK bridge -----------------------------------------------------
    @classmethod
    def from_sitk(cls, image) -> "Grid":
        """The Grid of a SimpleITK image (size, spacing and origin in mm, direction)."""
        return cls(size=image.GetSize(), spacing=image.GetSpacing(),
                   origin=image.GetOrigin(), direction=image.GetDirection())

    def apply_to_sitk(self, image):
        """Set this grid's spacing, origin and direction on a SimpleITK image and return it."""
        image.SetSpacing(self.spacing)
        image.SetOrigin(self.origin)
        image.SetDirection(self.direction)
        return image

    def to_sitk(self, array: np.ndarray, is_vector: bool | None = None):
        """Wrap a (Z,Y,X) or (Z,Y,X,C) array as a SimpleITK image on this grid."""
        import SimpleITK as sitk

        array = np.asarray(array)
        if is_vector is None:
            is_vector = array.ndim == 4
        expected = self.shape + ((array.shape[-1],) if is_vector else ())
        if array.shape != expected:
            raise ValueError(f"array shape {array.shape} does not match grid shape {expected}")
        return self.apply_to_sitk(sitk.GetImageFromArray(array, isVector=is_vector))


def _fmt(values) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in values) + ")"
