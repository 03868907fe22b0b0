"""Anatomy: a label volume plus a noise-free CT-like image on the scene grid.

Synthetic male pelvis (seeded, parametric; ``pelvis.py`` with ``bones``, ``organs``, ``tissues``),
LPS mm, body frame with the nominal prostate centre at (0, 0, 0) (+x left, +y posterior,
+z superior); labels and their materials in ``solver.labels``; image in ``ct``; imported label
maps in ``imported``. ``day2_anatomy`` redraws the same patient at another bladder and rectum
filling (paper section 3.1 without the inverse crime).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import labels as L
from ..grid import Grid


@dataclass
class AnatomyVolume:
    grid: Grid
    labels: np.ndarray                 # (Z,Y,X) uint8, canonical ids of solver.labels
    image: np.ndarray                  # (Z,Y,X) float32, noise-free CT-like HU
    labels_table: dict[int, str] = field(default_factory=lambda: dict(L.PELVIS_LABELS))
    params: dict = field(default_factory=dict)  # realised shape parameters (mm)


from .ct import ct_image  # noqa: E402
from .imported import export_anatomy, map_labels, read_imported  # noqa: E402
from .pelvis import day2_anatomy, synthetic_pelvis  # noqa: E402


def acquisition_noise(shape, grid: Grid, sigma_hu: float, corr_mm: float, rng: np.random.Generator,
                      nps: str = "ramp", cutoff: float = 1.0) -> np.ndarray:
    """Independent per-image noise, float32 (solver.imaging.ct_noise; Gaussian-correlated if corr_mm > 0)."""
    from ..imaging import ct_noise
    return ct_noise(grid, sigma_hu, rng, nps="smooth" if corr_mm > 0 else nps, cutoff=cutoff, corr_mm=corr_mm)


def build_anatomy(scene) -> AnatomyVolume:
    """The anatomy of a scene (synthetic on the scene grid, or imported with its own grid)."""
    a = scene.anatomy
    if a.kind == "synthetic":
        return synthetic_pelvis(scene.grid.to_grid(), a.seed, a.shape, scene.image, a.filling)
    return read_imported(a, scene.image, scene.seed)


def build_day2(scene) -> AnatomyVolume:
    """Day-2 anatomy of a scene whose load is a ``MatchLoad`` (synthetic anatomies only)."""
    a = scene.anatomy
    if a.kind != "synthetic":
        raise ValueError("a day-2 anatomy is drawn by the synthetic generator; an imported anatomy "
                         "brings its day 2 as a target label map (SurfaceLoad.target_labels_path)")
    vol, _ = day2_anatomy(scene.grid.to_grid(), a.seed, a.shape, a.filling, scene.load.day2, scene.image)
    return vol


__all__ = ["AnatomyVolume", "acquisition_noise", "build_anatomy", "build_day2", "ct_image", "day2_anatomy",
           "export_anatomy", "map_labels", "read_imported", "synthetic_pelvis"]
