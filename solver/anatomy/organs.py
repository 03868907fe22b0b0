"""Prostate, bladder and rectum of the synthetic pelvis, drawn from the patient and one day's filling.

- prostate: tapered, tilted ellipsoid (wider at the base) with a rigid pose (rotation about the
  LR axis through the apex, then a translation) so a day-2 anatomy can move it (``day2_pose``);
- bladder: outer ellipsoid of the urine volume plus a wall of uniform thickness; its base
  (bladder neck) rests ``bladder_gap_mm`` above the prostate base, its posterior wall on the
  seminal vesicles / rectum, so filling grows it superiorly, anteriorly and laterally, and
  presses the base down by ``BASE_DESCENT_MM_PER_100ML`` (clipped to +-4 mm); the day's shape
  (``Filling.bladder_lean_mm``, ``bladder_aspect``) leans the dome over the fixed neck (a shear
  growing from 0 at the neck to the full lean at the dome) and changes the aspect at a kept volume;
- rectum: elliptic cross-sections (LR 1.15 r, AP 0.9 r) along a curved centreline: the anal canal
  runs down and back from the anorectal junction below the prostate apex, the rectum climbs
  along the sacral concavity on its mesorectal fat, the rectosigmoid drifts left. The posterior
  wall stays where the patient's mesorectum puts it; a distension bump of the filling grows the
  radius, so the anterior wall moves anteriorly by twice the radius change; the day's
  ``rectum_lateral_mm`` shifts the centreline sideways over that bump, and ``rectum_pocket_mm``
  widens (or narrows) a shorter stretch elsewhere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bones import sacrum_front_y
from .shapes import rot_x, smooth_profile

BASE_DESCENT_MM_PER_100ML = 1.5
RECTAL_TRANSMISSION = 0.8   # day-2 prostate: share of the anterior rectal-wall push it takes
BLADDER_TRANSMISSION = 0.5  # share of the bladder-base descent the prostate base takes


@dataclass
class Patient:
    """Patient-fixed geometry drawn once per seed (mm, body frame)."""
    pc: np.ndarray          # prostate centre
    pa: np.ndarray          # prostate semi-axes
    tilt: float             # prostate tilt about LR (deg)
    sacrum_y0: float
    rect_x0: float
    rect_amp_r: float       # ampulla radius at zero distension
    rect_gap: float         # tissue between prostate and the undistended rectum (mm)
    bladder_y: float        # bladder centre offset (y) from the prostate centre at 150 mL
    bladder_x: float
    bladder_shape: np.ndarray  # LR : AP : SI aspect of the full bladder


def prostate_points(x: np.ndarray, pt: Patient, pose=None) -> np.ndarray:
    """Prostate mask; ``pose`` = (R (3,3), t (3,), pivot (3,)) maps day-1 points p to R (p - pivot) + pivot + t."""
    p = x
    if pose is not None:
        R, t, piv = pose
        p = (x - piv - t) @ R + piv         # inverse rigid map: R^T (x - piv - t) + piv
    q = (p - pt.pc) @ rot_x(pt.tilt)
    taper = 1.0 + 0.15 * np.clip(q[..., 2] / pt.pa[2], -1, 1)
    return ((q[..., 0] / (pt.pa[0] * taper)) ** 2 + (q[..., 1] / (pt.pa[1] * taper)) ** 2
            + (q[..., 2] / pt.pa[2]) ** 2) <= 1.0


def prostate_landmarks(pt: Patient) -> tuple[np.ndarray, np.ndarray]:
    """Apex and base points of the day-1 prostate (mm)."""
    axis = rot_x(pt.tilt) @ np.array([0.0, 0.0, 1.0])
    return pt.pc - pt.pa[2] * axis, pt.pc + pt.pa[2] * axis


def bladder_outer(x: np.ndarray, pt: Patient, filling, gap_mm: float, wall_mm: float,
                  neck_shift_y: float = 0.0) -> tuple[np.ndarray, dict]:
    """Outer bladder mask for a urine volume (mL) and its realised geometry.

    ``neck_shift_y``: AP shift of the bladder neck with the prostate base (day 2); the bladder follows
    it fully at its base and by 30 % at its dome (a sheared ellipsoid)."""
    v_out = filling.bladder_volume_ml * 1000.0 * (1.0 + 3.0 * wall_mm / 30.0)  # lumen + wall, ~30 mm radius
    fill = np.clip(filling.bladder_volume_ml / 300.0, 0.2, 1.5)
    aspect = pt.bladder_shape * np.array([1.0, 1.0, 0.65 + 0.35 * fill])      # an emptier bladder is flatter
    aspect = aspect * np.asarray(filling.bladder_aspect, float)  # the day's shape
    k = np.cbrt(v_out / (4.0 / 3.0 * np.pi * np.prod(aspect)))
    a = k * aspect
    descent = float(np.clip(BASE_DESCENT_MM_PER_100ML * (filling.bladder_volume_ml - 150.0) / 100.0, -4.0, 4.0))
    _, base = prostate_landmarks(pt)
    z_neck = base[2] + gap_mm - descent
    post = pt.pc[1] + pt.bladder_y + 28.0                    # posterior wall limit (on the seminal vesicles)
    c = np.array([pt.bladder_x, post - a[1], z_neck + 0.85 * a[2]])
    d = x - c
    h = np.clip((x[..., 2] - z_neck) / (1.85 * a[2]), 0.0, 1.0)
    d[..., 1] -= neck_shift_y * (1.0 - 0.7 * h)
    lean = filling.bladder_lean_mm   # the dome leans, the neck stays
    d[..., 0] -= lean[0] * h
    d[..., 1] -= lean[1] * h
    zs = np.where(d[..., 2] < 0, a[2] * 0.85, a[2])          # flattened base
    m = (d[..., 0] / a[0]) ** 2 + (d[..., 1] / a[1]) ** 2 + (d[..., 2] / zs) ** 2 <= 1.0
    return m, {"centre_mm": c.tolist(), "semi_axes_mm": a.tolist(), "base_descent_mm": descent,
               "neck_shift_y_mm": float(neck_shift_y)}


def rectum_geometry(z: np.ndarray, pt: Patient, filling) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline (xc, yc) and radius r of the rectum at heights z (mm), for one day's filling."""
    apex, _ = prostate_landmarks(pt)
    z_ar = apex[2] - 10.0                                     # anorectal junction
    canal = 1.0 / (1.0 + np.exp(-(z - z_ar) / 5.0))          # 0 in the anal canal, 1 above
    upper = 1.0 / (1.0 + np.exp(-(z - (z_ar + 75.0)) / 10.0))
    r0 = 7.0 + (pt.rect_amp_r - 7.0) * canal - 3.5 * upper
    def stretch(centre_mm, length_mm):  # smooth bump along the rectum, centred relative to the prostate
        return np.exp(-0.5 * ((z - (pt.pc[2] + centre_mm)) / (0.5 * length_mm)) ** 2)
    bump = stretch(filling.rectum_distension_center_mm, filling.rectum_distension_length_mm)
    pocket = stretch(filling.rectum_pocket_center_mm, filling.rectum_pocket_length_mm)
    r = np.maximum(r0 + (filling.rectum_distension_mm * bump
                         + filling.rectum_pocket_mm * pocket) * canal, 3.0)
    # posterior wall on the mesorectum, following the sacral curve; at the prostate the empty (day-1
    # nominal) rectum's anterior wall lies ``gap_mm`` behind the prostate; the canal turns down and back
    y_ref = pt.pc[1] + pt.pa[1] + pt.rect_gap + 1.8 * pt.rect_amp_r
    y_post_rect = y_ref + sacrum_front_y(z, pt.sacrum_y0) - sacrum_front_y(np.asarray(pt.pc[2]), pt.sacrum_y0)
    y_post_canal = (y_ref + sacrum_front_y(np.asarray(z_ar), pt.sacrum_y0)
                    - sacrum_front_y(np.asarray(pt.pc[2]), pt.sacrum_y0) - 0.9 * pt.rect_amp_r + 7.0 + 0.7 * (z_ar - z))
    y_post = canal * y_post_rect + (1.0 - canal) * np.maximum(y_post_canal, y_post_rect - 10.0)
    yc = y_post - 0.9 * r
    xc = pt.rect_x0 + 7.0 * np.clip((z - 45.0) / 40.0, 0.0, None) \
        + filling.rectum_lateral_mm * bump * canal   # the distension bulges to one side
    return xc, yc, r


def rectum_outer(x: np.ndarray, pt: Patient, filling) -> tuple[np.ndarray, tuple]:
    """Outer rectum mask (elliptic sections) and its centreline arrays (xc, yc, r) at every point."""
    xc, yc, r = rectum_geometry(x[..., 2], pt, filling)
    m = ((x[..., 0] - xc) / (1.15 * r)) ** 2 + ((x[..., 1] - yc) / (0.9 * r)) ** 2 <= 1.0
    return m, (xc, yc, r)


def rectal_gas(x: np.ndarray, lumen: np.ndarray, centre, filling, wall_mm: float) -> np.ndarray:
    """Gas part of the rectal lumen: the anterior (up when supine) share g(z) of each section,
    g varying smoothly along the rectum around ``filling.rectum_gas``; the rest is stool."""
    xc, yc, r = centre
    z = x[..., 2]
    rng = np.random.default_rng([int(filling.content_seed), 7311])
    g = np.clip(filling.rectum_gas + 0.25 * smooth_profile(rng, z, 25.0), 0.0, 0.9)
    rin = np.maximum(0.9 * r - wall_mm, 1e-6)
    return lumen & ((x[..., 1] - yc) < -(1.0 - 2.0 * g) * rin)


def day2_pose(pt: Patient, day1, day2) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Rigid day-2 pose of the prostate, defined geometrically from the two fillings (no mechanics).

    The anterior rectal wall moves anteriorly by dA(z) = 2 (r2 - r1)(z) minus the shift of the posterior
    wall (none); the prostate takes RECTAL_TRANSMISSION of it where it touches the rectum (at its apex and
    base height), and its base takes BLADDER_TRANSMISSION of the bladder-base descent. The prostate turns
    about the LR axis through its apex (held by the pelvic floor and puboprostatic ligaments) and the
    apex translates by its own push: clinical prostate motion is mainly AP translation and rotation about
    LR with rectal filling.
    """
    apex, base = prostate_landmarks(pt)
    zs = np.array([apex[2], base[2]])
    _, y1, r1 = rectum_geometry(zs, pt, day1)
    _, y2, r2 = rectum_geometry(zs, pt, day2)
    ant = (y2 - 0.9 * r2) - (y1 - 0.9 * r1)          # change of the anterior-wall y (negative: anterior)
    # an emptying rectum lets the prostate sag back by less than it pushes
    push = RECTAL_TRANSMISSION * np.minimum(ant, 0.0) + 0.3 * np.maximum(ant, 0.0)

    def desc(f):
        return float(np.clip(BASE_DESCENT_MM_PER_100ML * (f.bladder_volume_ml - 150.0) / 100.0, -4, 4))
    d_desc = BLADDER_TRANSMISSION * (desc(day2) - desc(day1))
    new_apex = apex + np.array([0.0, push[0], 0.0])
    new_base = base + np.array([0.0, push[1], -d_desc])
    v1, v2 = base - apex, new_base - new_apex
    ang = np.arctan2(v2[1], v2[2]) - np.arctan2(v1[1], v1[2])   # rotation about +x taking v1 towards v2
    R = rot_x(-np.rad2deg(ang))
    t = new_apex - apex
    info = {"apex_shift_mm": t.tolist(), "rotation_deg": float(-np.rad2deg(ang)),
            "base_shift_mm": (R @ (base - apex) + apex + t - base).tolist(),
            "rectal_anterior_wall_shift_mm": ant.tolist(), "bladder_base_descent_mm": d_desc}
    return R, t, apex, info
