"""The synthetic male pelvis: patient geometry per seed, one day's filling, labels and CT image.

``synthetic_pelvis(grid, seed, shape, image, filling)`` draws the patient from ``seed`` (bones,
muscles, fat compartments, prostate shape, rectal course) and the bladder and rectum from
``filling`` (solver.scene.Filling). ``day2_anatomy`` redraws the same patient at another filling:
bladder and rectum from the generator itself, the prostate moved rigidly by ``organs.day2_pose``,
and everything else unchanged. Painting order (later wins): soft tissue, fat compartments,
muscles, bone, prostate, bladder, rectum; bladder and rectum keep their gaps to the prostate
(it never touches a driven wall) and 3 mm to bone.
"""
from __future__ import annotations

import numpy as np

from .. import labels as L
from ..grid import Grid
from .bones import pelvic_bones
from .organs import (Patient, bladder_outer, day2_pose, prostate_landmarks, prostate_points, rectal_gas,
                     rectum_geometry, rectum_outer)
from .shapes import edt_inside, edt_outside, jitter
from .tissues import paint_fat, paint_muscles


def draw_patient(seed: int, shape) -> tuple[Patient, np.random.Generator]:
    """Patient-fixed parameters of ``seed`` (and the generator positioned after them)."""
    rng = np.random.default_rng([int(seed), 20081])
    var = float(shape.variation)
    pa = jitter(rng, shape.prostate_semi_axes, var)
    pc = rng.uniform(-2.0, 2.0, 3) * var / 0.12
    pt = Patient(pc=pc, pa=pa, tilt=float(rng.uniform(-15.0, 15.0)), sacrum_y0=0.0,
                 rect_x0=float(rng.uniform(-4, 4)), rect_amp_r=float(jitter(rng, shape.rectum_radius_mm, var)),
                 rect_gap=float(shape.rectum_gap_mm),
                 bladder_y=float(rng.uniform(-4, 4)), bladder_x=float(rng.uniform(-3, 3)),
                 bladder_shape=jitter(rng, (1.3, 1.0, 1.0), var))
    return pt, rng


def synthetic_pelvis(grid: Grid, seed: int, shape, image=None, filling=None, prostate_pose=None):
    """Seeded synthetic pelvis on ``grid`` at one day's ``filling``; returns an AnatomyVolume."""
    from . import AnatomyVolume
    from .ct import ct_image
    from ..scene import Filling, ImageSettings
    image = image or ImageSettings()
    filling = filling or Filling()
    pt, rng = draw_patient(seed, shape)
    sp = np.asarray(grid.spacing, float)[::-1]
    x = grid.voxel_centers()
    bone, lm = pelvic_bones(x, rng, pt.pa)
    pt.sacrum_y0 = lm["sacrum_y0_mm"]
    apex, base = prostate_landmarks(pt)
    prost = prostate_points(x, pt, prostate_pose)
    neck = 0.0
    if prostate_pose is not None:   # the bladder neck sits on the prostate base and follows its AP shift
        R, t, piv = prostate_pose
        neck = float((R @ (base - piv) + piv + t - base)[1])
    blad, binfo = bladder_outer(x, pt, filling, shape.bladder_gap_mm, shape.bladder_wall_mm, neck)
    rect, centre = rectum_outer(x, pt, filling)
    d_prost = edt_outside(prost, sp)
    d_bone = edt_outside(bone, sp)
    blad &= (d_prost > shape.bladder_gap_mm) & (d_bone > 3.0)
    rect &= (d_prost > shape.rectum_gap_mm) & (d_bone > 3.0) & (edt_outside(blad, sp) > 4.0)
    b_lumen = blad & (edt_inside(blad, sp) > shape.bladder_wall_mm)
    r_lumen = rect & (edt_inside(rect, sp) > shape.rectum_wall_mm)

    lab = np.full(grid.shape, L.SOFT_TISSUE, dtype=np.uint8)
    organs = prost | blad | rect | bone
    z_ar = apex[2] - 10.0
    # muscles and fat compartments belong to the patient: drawn around the nominal (empty) rectum
    nominal = rectum_geometry(x[..., 2], pt, Filling(rectum_distension_mm=0.0))
    xc, yc, r = nominal
    k_ar = int(np.argmin(np.abs(x[..., 2].reshape(-1) - z_ar)))
    marks = {"pc": pt.pc, "pa": pt.pa, "sym": np.asarray(lm["symphysis_mm"]), "hip": np.asarray(lm["hip_centre_mm"]),
             "apex": apex, "z_ar": z_ar, "y_ar": float(yc.reshape(-1)[k_ar]), "rect_centre": nominal}
    smooth_vox = 8.0 / sp
    paint_fat(lab, x, ~organs, marks, rng, d_prost, float(sp.min()), smooth_vox)
    paint_muscles(lab, x, ~organs & ~np.isin(lab, (L.FAT,)), marks)
    lab[bone] = L.BONE
    # Denonvilliers' fascia: the tissue between prostate and rectum (within the gap, behind the prostate)
    reach = shape.rectum_gap_mm + 2.5
    behind = (x[..., 1] > pt.pc[1]) & (d_prost <= reach) & (edt_outside(rect, sp) <= reach)
    lab[behind & ~organs] = L.RECTOPROSTATIC_FASCIA
    lab[prost] = L.PROSTATE
    lab[blad] = L.BLADDER
    lab[b_lumen] = L.BLADDER_LUMEN
    lab[rect] = L.RECTUM
    lab[r_lumen] = L.RECTUM_LUMEN
    gas = rectal_gas(x, r_lumen, centre, filling, shape.rectum_wall_mm)

    img = ct_image(lab, grid, rng, image, gas=gas, content_seed=filling.content_seed)
    params = {"seed": int(seed), "prostate_center_mm": pt.pc.tolist(), "prostate_semi_axes_mm": pt.pa.tolist(),
              "prostate_tilt_deg": pt.tilt, "prostate_apex_mm": apex.tolist(), "prostate_base_mm": base.tolist(),
              "bladder": binfo, "rectum_ampulla_radius_mm": pt.rect_amp_r, "filling": filling.model_dump(),
              **lm, "volumes_ml": {L.PELVIS_LABELS[k]: float((lab == k).sum() * np.prod(sp) / 1000.0)
                                   for k in np.unique(lab) if k != L.OUTSIDE}}
    return AnatomyVolume(grid=grid, labels=lab, image=img, params=params)


def day2_anatomy(grid: Grid, seed: int, shape, day1, day2, image=None):
    """The same patient at the filling ``day2`` (bladder, rectum redrawn; prostate moved by ``day2_pose``).

    Returns (AnatomyVolume, pose info). The prostate's day-2 position comes from geometry alone, not
    from the FEM, so matching bladder and rectum with the FEM and comparing prostates is not circular.
    """
    pt, _ = draw_patient(seed, shape)
    pt.sacrum_y0 = sacrum_y0(seed, shape)
    R, t, piv, info = day2_pose(pt, day1, day2)
    vol = synthetic_pelvis(grid, seed, shape, image, day2, prostate_pose=(R, t, piv))
    vol.params["day2_prostate_pose"] = {"R": R.tolist(), "t_mm": t.tolist(), "pivot_mm": piv.tolist(), **info}
    return vol, (R, t, piv)


def sacrum_y0(seed: int, shape) -> float:
    """The sacrum position drawn for ``seed`` (same draw order as synthetic_pelvis)."""
    _, rng = draw_patient(seed, shape)
    _, lm = pelvic_bones(np.zeros((1, 3)), rng, np.ones(3))
    return lm["sacrum_y0_mm"]
