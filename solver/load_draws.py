"""Per-case load patterns drawn from a seed (suite cases are independent, not rescaled copies).

A surface load (experiment 1 and the ladder) draws, from its own generator:
- the bladder: filling (dome up, base down onto the prostate) or voiding (the reverse), the
  dome change and base motion independently, the lateral and anterior growth rates, a
  left/right asymmetry of the filling, a tilt of its growth axis (up to 30 deg AP, 20 deg LR)
  and a translation of the whole bladder (up to 3, 2, 1 mm LR, AP, SI);
- the rectum: either *gas* moving (one stretch distends while another, 25 mm or more away,
  narrows as the gas leaves it) or *stool* arriving (one longer stretch distends), with where
  along the rectum (relative to the prostate's mid-height) and how long each stretch is.
The load is shared between the organs (the bladder takes a drawn ``share`` in [0.2, 0.8] of
twice its nominal amplitude, the rectum the rest), so which organ drives the case varies.
``magnitude`` multiplies the whole pattern (the load's ``scale``); amplitudes are drawn within
+-25 % of the shared nominal ones (``NOMINAL``), so ladder rungs keep their order of magnitude
while their patterns differ. The pressure load draws the inward bladder pressure within +-40 % of nominal.
"""
from __future__ import annotations

import numpy as np

from .scene import PressureLoad, RectalSegment, SurfaceLoad

# nominal amplitudes (mm, kPa): the scene defaults at which experiment 1 stays linear (scene.py)
NOMINAL = {"dome_mm": 2.5, "base_mm": 2.5, "rectum_mm": 3.5, "pressure_kPa": -0.45}
P_FILLING = 0.5          # the bladder fills or voids between the two scans
GAS_MIN_SEPARATION_MM = 25.0
PRESSURE_GRADIENT_MAX = 0.025  # 1/mm
SHIFT_MM = np.array([3.0, 2.0, 1.0])  # largest bladder translation per axis (LR, AP, SI) at share 0.5
# day-2 shape (draw_day2_load): largest bladder-dome lean (LR, AP mm), aspect factors, rectal bulge, gas pocket
DAY2_LEAN_MM = (12.0, 10.0)
DAY2_ASPECT = (0.85, 1.2)
DAY2_RECTUM_LATERAL_MM = 6.0
P_POCKET = 0.6


def _amp(rng: np.random.Generator, nominal: float) -> float:
    return float(nominal * rng.uniform(0.75, 1.25))


def _rectal_segments(rng: np.random.Generator, weight: float) -> tuple[str, list[RectalSegment]]:
    d = weight * _amp(rng, NOMINAL["rectum_mm"])
    if rng.uniform() < 0.5:
        c_in = rng.uniform(-30.0, 40.0)
        side = rng.choice([-1.0, 1.0])
        c_out = c_in + side * rng.uniform(GAS_MIN_SEPARATION_MM, 45.0)
        return "gas", [RectalSegment(center_mm=float(c_in), length_mm=float(rng.uniform(15.0, 30.0)), distension_mm=d),
                       RectalSegment(center_mm=float(c_out), length_mm=float(rng.uniform(15.0, 30.0)),
                                     distension_mm=-float(d * rng.uniform(0.3, 0.8)))]
    return "stool", [RectalSegment(center_mm=float(rng.uniform(-20.0, 30.0)), length_mm=float(rng.uniform(30.0, 60.0)),
                                   distension_mm=d)]


def draw_surface_load(rng: np.random.Generator, magnitude: float = 1.0) -> tuple[SurfaceLoad, dict]:
    """(a surface load with a drawn pattern at ``magnitude`` x nominal, tags describing it)."""
    filling = bool(rng.uniform() < P_FILLING)
    share = float(rng.uniform(0.2, 0.8))  # of the load on the bladder; the rectum takes the rest
    sign = (1.0 if filling else -1.0) * 2.0 * share
    content, segs = _rectal_segments(rng, 2.0 * (1.0 - share))
    load = SurfaceLoad(
        bladder_change_mm=sign * _amp(rng, NOMINAL["dome_mm"]),
        bladder_base_descent_mm=sign * float(NOMINAL["base_mm"] * rng.uniform(0.3, 1.25)),
        bladder_lateral_fraction=float(rng.uniform(0.15, 0.6)),
        bladder_anterior_fraction=float(rng.uniform(0.15, 0.6)),
        bladder_lateral_asymmetry=float(rng.uniform(-0.6, 0.6)),
        bladder_tilt_deg=(float(rng.uniform(-30.0, 30.0)), float(rng.uniform(-20.0, 20.0))),
        bladder_shift_mm=tuple(float(v) for v in 2.0 * share * rng.uniform(-1.0, 1.0, 3) * SHIFT_MM),
        rectum_segments=segs, scale=float(magnitude))
    return load, {"bladder": "filling" if filling else "voiding", "rectal_content": content,
                  "bladder_share": round(share, 3)}


def draw_pressure_load(rng: np.random.Generator, magnitude: float = 1.0) -> tuple[PressureLoad, dict]:
    """(an inward bladder pressure within +-40 % of nominal, with a gradient along a random direction; tags).

    The gradient changes the pressure by up to +-``PRESSURE_GRADIENT_MAX`` per mm (relative), i.e.
    by +-50 to 75 % across a bladder of 60 mm: the wall is pulled in more on one side.
    """
    p = float(NOMINAL["pressure_kPa"] * rng.uniform(0.6, 1.4))
    d = rng.standard_normal(3)
    g = d / np.linalg.norm(d) * rng.uniform(0.6, 1.0) * PRESSURE_GRADIENT_MAX
    return PressureLoad(bladder_pressure_kPa=p, gradient_per_mm=tuple(float(v) for v in g),
                        scale=float(magnitude)), {}


def match_available() -> bool:
    """Whether this build has the anatomy generator's day-2 match load (``scene.MatchLoad``)."""
    from . import scene
    return hasattr(scene, "MatchLoad")


def draw_day2_load(rng: np.random.Generator, magnitude: float = 1.0):
    """(experiment 1 as the paper's section 3.1: a ``MatchLoad`` to the same patient redrawn at a drawn day-2
    filling, tags). Needs ``scene.MatchLoad`` (see ``match_available``).

    The bladder fills (60 %) or voids by 20 to 80 mL from the day-1 volume of ``scene.Filling``, and
    takes a day-2 shape of its own: its dome leans by up to ``DAY2_LEAN_MM`` (LR, AP: more often
    anterior, where the abdominal wall gives) and its aspect changes by a factor in
    ``DAY2_ASPECT`` per axis. The rectum distends by 4 to 12 mm over 40 to 90 mm centred -15 to
    +30 mm from the prostate, bulging up to ``DAY2_RECTUM_LATERAL_MM`` to one side, with a drawn
    gas fraction and gas/stool pattern; in ``P_POCKET`` of the draws a shorter gas pocket (or an
    emptied stretch) sits elsewhere along it. ``magnitude`` is the load's scale.

    Why the shape: with volume alone, every filling of every patient moved the bladder the same
    way, and pelvis-v1's hidden exp1 draws correlated 0.93 to 0.96 with a public one.
    """
    from .scene import Filling, MatchLoad

    day1 = Filling()
    filling = bool(rng.uniform() < 0.6)
    dv = (1.0 if filling else -1.0) * float(rng.uniform(20.0, 80.0))
    pocket = bool(rng.uniform() < P_POCKET)
    lean = (float(rng.uniform(-1.0, 1.0) * DAY2_LEAN_MM[0]), float(rng.uniform(-1.0, 0.4) * DAY2_LEAN_MM[1]))
    day2 = Filling(bladder_volume_ml=float(np.clip(day1.bladder_volume_ml + dv, 40.0, 600.0)),
                   rectum_distension_mm=float(rng.uniform(4.0, 12.0)),
                   rectum_distension_center_mm=float(rng.uniform(-15.0, 30.0)),
                   rectum_distension_length_mm=float(rng.uniform(40.0, 90.0)),
                   rectum_gas=float(rng.uniform(0.05, 0.6)), content_seed=int(rng.integers(0, 2**31 - 1)),
                   bladder_lean_mm=lean,
                   bladder_aspect=tuple(float(v) for v in rng.uniform(*DAY2_ASPECT, 3)),
                   rectum_lateral_mm=float(rng.uniform(-1.0, 1.0) * DAY2_RECTUM_LATERAL_MM),
                   rectum_pocket_mm=float(rng.uniform(-3.0, 6.0)) if pocket else 0.0,
                   rectum_pocket_center_mm=float(rng.uniform(-20.0, 50.0)),
                   rectum_pocket_length_mm=float(rng.uniform(15.0, 35.0)))
    return MatchLoad(day2=day2, scale=float(magnitude)), {"bladder": "filling" if filling else "voiding",
                                                          "rectal_content": "day-2 anatomy",
                                                          "gas_pocket": pocket}


def draw_for(kind: str):
    """The draw function of a load kind (``surface``, ``pressure``, ``match``)."""
    return {"surface": draw_surface_load, "pressure": draw_pressure_load, "match": draw_day2_load}[kind]

