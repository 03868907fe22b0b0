"""What a hidden, unreleased suite's leaderboard releases: the Ladder (Blum & Hardt 2015).

README "Hidden-suite policy" gives the reasons; in short, per view (region, metric, stat):
- only a method with a score on every case of the suite has an aggregate;
- a team's complete methods are taken in the order they were completed (the time their last case
  was scored); the first is released, each later one only if it beats the team's best released
  value by more than ``step``; a released value is rounded to ``step``;
- std across cases is never shown (with n cases, mean and std are two equations in the scores).
A probe that changes one case to learn its score makes the method worse, or better by a rounded
fraction of the step, so it is not released: the aggregate the probe needs does not exist.
"""
from __future__ import annotations

import math
from collections import defaultdict

STEP = {"mm": 0.01, "1": 0.001}  # by metric unit; the release threshold and the rounding
NOT_RELEASED = "not better than the team's best by more than {step:g}"


def step_for(unit: str) -> float:
    """The ladder step of a metric unit (mm: 0.01 mm; dimensionless: 0.001)."""
    return STEP.get(unit, 0.001)


def _decimals(step: float) -> int:
    return max(0, -math.floor(math.log10(step)))


def round_to(value: float, step: float) -> float:
    """``value`` rounded to a multiple of ``step``, without binary noise."""
    return float(f"{round(value / step) * step:.{_decimals(step)}f}")


def shown(value: float, step: float) -> str:
    """A rounded value as text with the step's decimals (0.01 -> '2.30')."""
    return f"{value:.{_decimals(step)}f}"


def _improves(value: float, best: float, better: str, step: float) -> bool:
    return value < best - step if better == "lower" else value > best + step


def release(rows: list[dict], better: str, step: float) -> None:
    """Apply the ladder to one view's method rows, in place.

    Each row needs ``team``, ``mean`` (full precision; None if the method is incomplete),
    ``done_at`` (sortable, when its last case was scored) and ``method_id``. Released rows get the
    rounded mean; the others get mean None and a display that says why.
    """
    by_team: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        r["std"] = None
        if r["mean"] is not None:
            by_team[r["team"]].append(r)
    for team_rows in by_team.values():
        best = None
        for r in sorted(team_rows, key=lambda r: (r["done_at"], r["method_id"])):
            if best is None or _improves(r["mean"], best, better, step):
                best = r["mean"] = round_to(r["mean"], step)
                r["display"] = shown(best, step)
            else:
                r["mean"], r["display"] = None, NOT_RELEASED.format(step=step)
