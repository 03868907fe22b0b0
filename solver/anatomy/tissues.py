"""Muscles and fat compartments of the synthetic pelvis (body frame mm), painted before the organs.

- levator ani: a 6 mm funnel (elliptic sections) from the anorectal junction, where it slings
  around the rectum, up to its origin on the obturator fascia; at the prostate it lies against the
  prostate's side (a thin periprostatic layer between), anteriorly the levator hiatus stays open;
- obturator internus: a thick sheet on the medial face of the ischium and acetabulum;
- pelvic floor: urogenital diaphragm (external urethral sphincter) under the prostate apex and the
  external anal sphincter around the anal canal;
- gluteus (maximus posterolateral, medius/minimus on the outer iliac blade), iliopsoas in front of
  the hip, rectus abdominis in the anterior abdominal wall above the symphysis;
- fat: subcutaneous in front of the rectus/pubis and in the natal cleft, mesorectal inside the
  mesorectal fascia (thick behind, thin in front of the rectum), ischiorectal below/lateral to the
  levator and medial to the obturator internus, extraperitoneal pelvic fat around the bladder
  (retropubic and paravesical spaces, with soft-tissue vessels), and a thin patchy periprostatic layer.
"""
from __future__ import annotations

import numpy as np

from .. import labels as L
from .shapes import capsule, ellipsoid, smooth_noise

LEVATOR_MM = 6.0


def levator_funnel(x: np.ndarray, pc, pa, z_ar: float, y_ar: float) -> tuple[np.ndarray, np.ndarray]:
    """(rho, valid, ax): funnel radius in LR mm (= ax on its inner surface), the heights it spans, ax(z)."""
    z = x[..., 2]
    t = np.clip((z - z_ar) / (pc[2] - 6.0 - z_ar), 0.0, 1.0)       # 0 at the junction, 1 at mid-prostate
    above = np.clip((z - (pc[2] - 6.0)) / 30.0, 0.0, None)
    ax = 15.0 + (pa[0] + 1.5 - 15.0) * t + 28.0 * above
    ay = 15.0 + 25.0 * t + 6.0 * above
    yc = y_ar + (pc[1] + 20.0 - y_ar) * t
    s = np.sqrt((x[..., 0] / ax) ** 2 + ((x[..., 1] - yc) / ay) ** 2)
    return s * ax, (z >= z_ar - 8.0) & (z <= pc[2] + 28.0), ax


def paint_muscles(lab: np.ndarray, x: np.ndarray, free: np.ndarray, lm: dict) -> None:
    """Write muscle labels into ``lab`` where ``free`` (in place); ``lm`` holds the landmarks."""
    pc, pa, sym, hip = lm["pc"], lm["pa"], lm["sym"], lm["hip"]
    y, z = x[..., 1], x[..., 2]
    for s in (-1.0, 1.0):
        m = ellipsoid(x, (s * 47.0, 8.0, -4.0), (10.0, 36.0, 32.0)) <= 1.0
        lab[free & m] = L.OBTURATOR_INTERNUS
        glut = ellipsoid(x, (s * 78.0, 78.0, 5.0), (45.0, 38.0, 75.0)) <= 1.0
        glut |= (s * x[..., 0] > 88.0 + 0.25 * np.maximum(z - hip[2] - 6.0, 0.0)) & (z > hip[2] + 10.0) & (y > -15.0)
        lab[free & glut & (lab != L.OBTURATOR_INTERNUS)] = L.GLUTEUS
        psoas = capsule(x, (s * 58.0, 0.0, 125.0), (s * 72.0, hip[1] - 30.0, hip[2] - 10.0), 17.0)
        lab[free & psoas] = L.ILIOPSOAS
    rect_ab = (np.abs(x[..., 0]) > 3.0) & (np.abs(x[..., 0]) < 42.0) & (z > sym[2] + 14.0) \
        & (y > sym[1] - 24.0) & (y < sym[1] - 12.0)
    lab[free & rect_ab] = L.RECTUS_ABDOMINIS
    r_f, ok, ax = levator_funnel(x, pc, pa, lm["z_ar"], lm["y_ar"])
    hiatus = (np.abs(x[..., 0]) < pa[0] * 0.8) & (y < pc[1])
    lev = ok & (r_f >= ax) & (r_f <= ax + LEVATOR_MM) & ~hiatus
    lab[free & lev] = L.LEVATOR_ANI
    apex_z = lm["apex"][2]
    ugd = (np.abs(x[..., 0]) < 28.0) & (z < apex_z - 1.0) & (z > apex_z - 11.0) \
        & (y > sym[1] + 8.0) & (y < pc[1] + 12.0)
    lab[free & ugd] = L.PELVIC_FLOOR
    xc, yc, r = lm["rect_centre"]
    q = np.sqrt(((x[..., 0] - xc) / 1.15) ** 2 + ((x[..., 1] - yc) / 0.9) ** 2)
    eas = (z < lm["z_ar"] + 2.0) & (q > r) & (q <= r + 7.0)
    lab[free & eas] = L.PELVIC_FLOOR


def paint_fat(lab: np.ndarray, x: np.ndarray, free: np.ndarray, lm: dict, rng, d_prost: np.ndarray,
              spacing_min: float, smooth_vox) -> None:
    """Write the fat compartments into ``lab`` where it is still soft tissue and ``free`` (in place)."""
    pc, pa, sym = lm["pc"], lm["pa"], lm["sym"]
    y, z = x[..., 1], x[..., 2]
    open_ = free & (lab == L.SOFT_TISSUE)
    r_f, ok, ax = levator_funnel(x, pc, pa, lm["z_ar"], lm["y_ar"])
    inside_funnel = ok & (r_f < ax)
    below_funnel = ~inside_funnel & (z < pc[2] + 28.0)
    # subcutaneous: in front of the rectus / pubis, and the natal cleft behind the anal canal
    subcut = (y < sym[1] - 24.0) | ((y < sym[1] - 14.0) & (z < sym[2] + 14.0))
    subcut |= (z < lm["z_ar"] - 8.0) & (y > lm["y_ar"] + 16.0) & (np.abs(x[..., 0]) < 45.0)
    lab[open_ & subcut] = L.FAT
    open_ &= lab == L.SOFT_TISSUE
    # mesorectum: inside the mesorectal fascia (centre behind the rectum), above the levator sling
    xc, yc, r = lm["rect_centre"]
    meso = ((x[..., 0] - xc) / (1.15 * r + 9.0)) ** 2 + ((y - yc - 7.0) / (0.9 * r + 8.0)) ** 2 <= 1.0
    meso &= (z > lm["z_ar"]) & (d_prost > 3.0)
    lab[open_ & meso] = L.MESORECTAL_FAT
    open_ &= lab == L.SOFT_TISSUE
    # ischiorectal fossa: lateral to / below the levator, medial to the obturator internus
    fossa = below_funnel & (np.abs(x[..., 0]) < 55.0) & (np.abs(x[..., 0]) > 0.8 * pa[0]) & (y > pc[1] - 5.0) \
        & (z < pc[2] + 20.0)
    lab[open_ & fossa] = L.ISCHIORECTAL_FAT
    open_ &= lab == L.SOFT_TISSUE
    # extraperitoneal pelvic fat with vessels and bowel as soft tissue, away from the prostate
    blobs = smooth_noise(rng, lab.shape, smooth_vox)
    pelvic = (np.abs(x[..., 0]) < 70.0) & (d_prost > 6.0) & (blobs < 0.6) & ~(below_funnel & (z < pc[2]))
    lab[open_ & pelvic] = L.PELVIC_FAT
    open_ &= lab == L.SOFT_TISSUE
    # periprostatic: one thin patchy layer in front of and beside the prostate
    patch = smooth_noise(rng, lab.shape, smooth_vox * 0.5)
    peri = (d_prost > 0) & (d_prost <= max(3.0, spacing_min * 1.01)) & (y < pc[1] + 4.0) & (patch > 0.3)
    lab[open_ & peri] = L.PERIPROSTATIC_FAT
