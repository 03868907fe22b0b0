"""Noise-free CT-like image from a label volume (synthetic or imported alike).

HU per label (scene.image.hu, from solver.labels.TISSUES), a smooth tissue texture that moves
with the tissue (Gaussian-filtered noise, ``texture_corr_mm``, gain per label), bone as a cortex
(``cortex_mm`` deep, ``cortex_hu``; on coarser grids the outer voxel layer at its partial
volume) around trabecular marrow (a fine pattern of amplitude ``trabecular_hu``), the rectal lumen as gas (given mask, ``gas_hu``) or stool (a mottled mixture of
-120 to +60 HU with small gas bubbles), and a slight blur (partial volume, 0.5 voxel).
Acquisition noise is added per image by the pipeline (solver.imaging.ct_noise), not here.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .. import labels as L
from ..grid import Grid
from .shapes import edt_inside, smooth_noise


def _stool(shape, sp, rng) -> np.ndarray:
    mott = smooth_noise(rng, shape, 2.0 / sp)
    hu = -30.0 + 45.0 * mott
    bubbles = smooth_noise(rng, shape, 1.5 / sp) > 2.0
    hu[bubbles] = -700.0
    return hu


def ct_image(labels: np.ndarray, grid: Grid, rng: np.random.Generator, image, gas: np.ndarray | None = None,
             content_seed: int = 0) -> np.ndarray:
    """(Z,Y,X) float32 HU image of ``labels`` (canonical ids); ``image`` is a scene.ImageSettings."""
    sp = np.asarray(grid.spacing, float)[::-1]
    lut = np.zeros(256)
    gain_lut = np.ones(256)
    for lid, hu in image.hu.items():
        lut[int(lid)] = hu
    for lid, g in image.texture_gain.items():
        gain_lut[int(lid)] = g
    img = lut[labels]
    gain = gain_lut[labels]
    lumen = labels == L.RECTUM_LUMEN
    if lumen.any():
        st = _stool(labels.shape, sp, np.random.default_rng([int(content_seed), 991]))
        img[lumen] = st[lumen]
        gain[lumen] = 0.5
    if gas is not None:
        img[gas] = image.gas_hu
        gain[gas] = 0.3
    bone = labels == L.BONE
    if bone.any():
        depth = edt_inside(bone, sp)
        trab = smooth_noise(rng, labels.shape, 0.8 / sp)
        img[bone] += image.trabecular_hu * np.tanh(1.5 * trab[bone])
        if image.cortex_mm > 0:
            # the cortex, or on voxels coarser than it the outer voxel layer at its partial volume
            layer = max(image.cortex_mm, float(sp.min()))
            w = min(1.0, image.cortex_mm / float(sp.min()))
            rim = bone & (depth <= layer * 1.001)
            img[rim] = w * image.cortex_hu + (1.0 - w) * img[rim]
            gain[rim] = 3.0
    if image.texture_hu > 0:
        tex = smooth_noise(rng, labels.shape, image.texture_corr_mm / sp)
        img += image.texture_hu * gain * tex
    img = ndimage.gaussian_filter(img, 0.5, mode="nearest")
    return img.astype(np.float32)
