"""Pelvic bones of the synthetic pelvis (one rigid label), body frame mm (+x left, +y posterior, +z superior).

Per side s = -1 (right), +1 (left): the pubic body meeting its partner at the symphysis (4 mm of
fibrocartilage between), the superior pubic ramus to the acetabulum, the inferior pubic and
ischial rami to the ischial tuberosity, the ischial body and spine, the acetabulum as a shell
around the femoral head (2 mm joint space), femoral head and neck, and the iliac blade flaring
above the acetabulum; in the midline the sacrum (anteriorly concave, narrowing from the S1 wings
to the coccyx tip). Sizes from adult male pelvimetry in round numbers (symphysis about 40 mm
anterior of the prostate, femoral head radius 23 mm, inter-acetabular distance about 170 mm).
"""
from __future__ import annotations

import numpy as np

from .shapes import capsule, ellipsoid, segment_distance


def sacrum_front_y(z: np.ndarray, y0: float) -> np.ndarray:
    """Anterior surface of the sacrum/coccyx (y, mm) as a function of z: concave anteriorly."""
    return y0 - 0.003 * (z - 20.0) ** 2


def pelvic_bones(x: np.ndarray, rng: np.random.Generator, prostate_semi) -> tuple[np.ndarray, dict]:
    """Boolean bone mask on points x (Z,Y,X,3) and the realised landmarks (mm)."""
    z = x[..., 2]
    sym = np.array([0.0, -(prostate_semi[1] + 27.0) + rng.uniform(-3, 3), -6.0 + rng.uniform(-4, 4)])
    hip_x = 86.0 + rng.uniform(-3, 3)
    hip = np.array([hip_x, -2.0 + rng.uniform(-3, 3), 10.0 + rng.uniform(-3, 3)])
    sac_y0 = 70.0 + rng.uniform(-3, 3)
    bone = np.zeros(x.shape[:-1], bool)
    for s in (-1.0, 1.0):
        h = hip * np.array([s, 1, 1])
        body_a = sym + np.array([s * 5.0, 0.0, 10.0])
        body_b = sym + np.array([s * 18.0, 4.0, -12.0])
        bone |= capsule(x, body_a, body_b, 8.5)                                     # pubic body
        bone |= capsule(x, body_a + [s * 6.0, 0, 0], h + [-s * 22.0, -12.0, 8.0], 8.0)  # superior ramus
        tub = np.array([s * 50.0, 30.0, -38.0])
        bone |= capsule(x, body_b, tub, 6.5)                                         # inferior + ischial rami
        bone |= capsule(x, h + [-s * 16.0, 16.0, -8.0], tub, 11.0)                  # ischial body
        bone |= ellipsoid(x, tub, (10.0, 12.0, 9.0)) <= 1.0                          # ischial tuberosity
        bone |= capsule(x, (s * 52.0, 32.0, 0.0), (s * 38.0, 46.0, 2.0), 4.0)      # ischial spine
        r = np.sqrt(ellipsoid(x, h, (1.0, 1.0, 1.0)))
        bone |= r <= 23.0                                                            # femoral head
        bone |= (r >= 25.0) & (r <= 34.0) & (s * (x[..., 0] - h[0]) < 10.0)          # acetabulum
        bone |= capsule(x, h, h + [s * 34.0, 6.0, -28.0], 15.0)                     # femoral neck
        # iliac blade: a 10 mm plate along A-B in the axial plane, flaring laterally upwards
        zz = np.maximum(z - (h[2] + 6.0), 0.0)
        flare = np.stack([x[..., 0] - s * 0.25 * zz, x[..., 1], np.zeros_like(z)], axis=-1)
        d = segment_distance(flare, (s * 88.0, -22.0, 0.0), (s * 50.0, 62.0, 0.0))
        bone |= (d <= 5.5) & (z >= h[2] + 6.0)
        bone |= capsule(x, h + [-s * 6.0, 6.0, 14.0], h + [-s * 8.0, 30.0, 40.0], 12.0)  # acetabular roof
    # sacrum and coccyx: from the coccyx tip (z = -40) to S1, widening and thickening upwards
    yf = sacrum_front_y(z, sac_y0)
    frac = np.clip((z + 40.0) / 130.0, 0.0, 1.0)
    half_w = 8.0 + 46.0 * frac ** 0.8
    thick = 7.0 + 18.0 * frac
    across = np.abs(x[..., 0]) / np.maximum(half_w, 1e-6)
    back = yf + thick * np.sqrt(np.clip(1.0 - across ** 4, 0.0, 1.0))
    bone |= (z >= -40.0) & (x[..., 1] >= yf + 2.0 * across ** 2) & (x[..., 1] <= back) & (across <= 1.0)
    return bone, {"symphysis_mm": sym.tolist(), "hip_centre_mm": hip.tolist(), "sacrum_y0_mm": float(sac_y0)}
