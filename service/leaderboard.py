"""Leaderboard: per-method aggregates across a suite's cases of one per-case score value.

It reads ``latest_scores`` (the latest scored submission per method and case, kept by
crud.write_scores), so a render costs O(methods x cases) of the view. Hidden, unreleased suites
go through service.ladder (README "Hidden-suite policy").
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from . import ladder
from .board_cache import BoardCache
from .models import Case, LatestScore, Method, Submission, Suite, Team
from .names import csv_cell

STATS = ("mean", "std", "median", "p95", "max")
PERFECT = "perfect (truth inverse)"
CONTEXT_METRICS = ("truth_disp",)  # statistics of the truth itself: never aggregated for a hidden suite
CSV_COLUMNS = ("rank", "kind", "team", "method", "mean", "std", "display", "cases_scored", "cases_missing",
               "mean_runtime_s", "truth_uncertainty_mm")
COVERAGE_RULE = ("only methods scored on every case of the view are ranked; the identity and perfect rows are "
                 "over all of the view's cases")
IDENTITY = "identity (zero field)"
UNCERTAINTY_NOTE = ("differences smaller than the truth uncertainty ({u:.3g} mm, the mean over these cases of "
                    "each case's truth_uncertainty_mm) are not significant")

__all__ = ["BoardCache", "LeaderboardError", "Query", "build", "to_csv", "parse_metric", "fmt", "PERFECT",
           "IDENTITY", "COVERAGE_RULE", "known_regions"]


class LeaderboardError(ValueError):
    def __init__(self, code: str, message: str, hint: str = ""):
        super().__init__(message)
        self.code, self.message, self.hint = code, message, hint


@dataclass(frozen=True)
class Query:
    suite: str
    region: str = "domain"
    metric: str = "eps_abs"
    stat: str = "mean"
    split: str | None = None
    load_kind: str | None = None
    per_case: bool = False


def parse_metric(metric: str, stat: str) -> tuple[str, str]:
    """``eps_abs`` + stat, or the combined ``eps_abs_mean`` form."""
    from solver.scoring import METRICS

    if metric in METRICS:
        return metric, stat
    for s in STATS:
        if metric.endswith("_" + s) and metric[: -len(s) - 1] in METRICS:
            return metric[: -len(s) - 1], s
    raise LeaderboardError("unknown_metric", f"unknown metric {metric!r}", "one of: " + ", ".join(METRICS))


def fmt(mean: float | None, std: float | None) -> str:
    """A mean ± std as a short string (scientific notation below 0.01), "n/a" for None."""
    if mean is None:
        return "n/a"
    big = mean == 0 or abs(mean) >= 0.01  # else sub-resolution values, e.g. the perfect row
    m = f"{mean:.3f}" if big else f"{mean:.2e}"
    if std is None:
        return m
    return m + (f"({std:.3f})" if big else f"({std:.1e})")


def _agg(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=np.float64)
    # population std across cases; over one case there is no spread to show
    return float(a.mean()), (float(a.std()) if a.size > 1 else None)


def suite_case_count(session: Session, suite_id: int) -> int:
    """Number of cases in a suite."""
    return session.scalar(select(func.count(Case.id)).where(Case.suite_id == suite_id)) or 0


def _suite_and_cases(session: Session, q: Query, metric: str) -> tuple[Suite, list[Case]]:
    suite = session.scalar(select(Suite).where(Suite.name == q.suite))
    if suite is None:
        raise LeaderboardError("unknown_suite", f"no suite named {q.suite!r}", "GET /api/v1/suites lists them")
    hidden = not suite.per_case_scores_visible
    if hidden and q.per_case:
        raise LeaderboardError("hidden_suite", f"suite {suite.name} is hidden: only aggregates are shown",
                               "per-case scores appear once the organisers release the suite")
    if hidden and metric in CONTEXT_METRICS:
        raise LeaderboardError("hidden_suite", f"{metric} is a statistic of the hidden truth of suite {suite.name}",
                               "it is shown for public or released suites only")
    cq = select(Case).where(Case.suite_id == suite.id)
    if q.split:
        cq = cq.where(Case.split == q.split)
    if q.load_kind:
        cq = cq.where(Case.load_kind == q.load_kind)
    cases = list(session.scalars(cq.order_by(Case.case_id)))
    if hidden and (q.split or q.load_kind) and len(cases) < suite_case_count(session, suite.id):
        # a filter that leaves one or two cases would turn the aggregate into per-case scores
        raise LeaderboardError("hidden_suite", f"suite {suite.name} is hidden: filters by split or load kind "
                               "are not available until it is released", "ask for the whole suite's aggregate")
    return suite, cases


def _method_scores(session: Session, cases: list[Case], region: str, metric: str, stat: str) -> dict[int, dict]:
    """{method id: {team, method, values {case pk: value}, runtimes, done_at}} from latest_scores."""
    if not cases:
        return {}
    rows = session.execute(
        select(LatestScore.method_id, LatestScore.case_id, getattr(LatestScore, stat), Submission.runtime_s,
               Submission.finished_at, Method.name, Team.name)
        .join(Submission, Submission.id == LatestScore.submission_id)
        .join(Method, Method.id == LatestScore.method_id).join(Team, Team.id == Method.team_id)
        .where(LatestScore.case_id.in_([c.id for c in cases]), LatestScore.region == region,
               LatestScore.metric == metric)).all()
    out: dict[int, dict] = {}
    for mid, cpk, value, runtime, finished, mname, tname in rows:
        m = out.setdefault(mid, dict(team=tname, method=mname, values={}, runtimes=[], done_at=None))
        m["values"][cpk] = value
        if runtime is not None:
            m["runtimes"].append(runtime)
        if finished is not None and (m["done_at"] is None or finished > m["done_at"]):
            m["done_at"] = finished
    return out


def _method_row(mid: int, m: dict, cases: list[Case], hidden: bool, per_case: bool) -> dict:
    case_ids = {c.id: c.case_id for c in cases}
    per = {case_ids[cpk]: v for cpk, v in m["values"].items()}
    vals = [v for v in per.values() if v is not None]
    mean, std = _agg(vals)
    display = fmt(mean, std)
    if hidden and len(vals) < len(cases):
        # an aggregate over a subset of hidden cases would reveal per-case scores
        mean = std = None
        display = "incomplete"
    return dict(rank=None, kind="method", team=m["team"], method=m["method"], mean=mean, std=std,
                display=display, cases_scored=len(vals), cases_missing=len(cases) - len(vals),
                mean_runtime_s=float(np.mean(m["runtimes"])) if m["runtimes"] else None,
                cases=dict(sorted(per.items())) if per_case else None, method_id=mid,
                done_at=str(m["done_at"] or ""))


def _rank(rows: list[dict], better: str, ranked: bool = True) -> None:
    """Methods scored on every case of the view are ranked, by the metric's better direction (equal
    values share a rank). Methods with missing cases are listed after them, unranked: a mean over
    other cases is not comparable (COVERAGE_RULE). Context quantities (``ranked=False``) rank nothing."""
    def key(r):
        m = r["mean"]
        return (m is None, r["cases_missing"], (m if better == "lower" else -m) if m is not None else 0.0)

    rows.sort(key=lambda r: (key(r), r["team"], r["method"]))
    prev, rank = None, 0
    for i, r in enumerate(rows, 1):
        if key(r) != prev:
            rank, prev = i, key(r)
        r["rank"] = rank if ranked and r["mean"] is not None and r["cases_missing"] == 0 else None


def known_regions(cases: list[Case]) -> list[str]:
    """Regions scored on these cases: those of their truth self-scores (every scored region has one)."""
    return sorted({r for c in cases for r in (c.truth_self_score or {})})


def build(session: Session, q: Query) -> dict:
    """The board of one view (region, metric, stat, filters) as a dict matching schemas.Leaderboard."""
    from solver.scoring import METRICS

    metric, stat = parse_metric(q.metric, q.stat)
    if stat not in STATS:
        raise LeaderboardError("unknown_stat", f"unknown stat {stat!r}", "one of: " + ", ".join(STATS))
    suite, cases = _suite_and_cases(session, q, metric)
    regions = known_regions(cases)
    if cases and regions and q.region not in regions:
        raise LeaderboardError("unknown_region", f"suite {suite.name} has no scored region {q.region!r}",
                               "one of: " + ", ".join(regions))
    hidden = not suite.per_case_scores_visible
    better, unit = METRICS[metric].better, METRICS[metric].unit
    step = ladder.step_for(unit) if hidden else None
    rows = [_method_row(mid, m, cases, hidden, q.per_case)
            for mid, m in _method_scores(session, cases, q.region, metric, stat).items()]
    if hidden:
        ladder.release(rows, better, step)
    _rank(rows, better, ranked=metric not in CONTEXT_METRICS)
    for r in rows:
        r.pop("method_id"), r.pop("done_at")
    fixed = [r for r in (_perfect_row(cases, q.region, metric, stat, q.per_case, step),
                         None if hidden else _identity_row(session, cases, q.region, metric, stat, q.per_case))
             if r is not None]
    uncertainty = _uncertainty(cases, q.region, unit, step)
    for r in fixed + rows:
        r["truth_uncertainty_mm"] = uncertainty
    return dict(suite=suite.name, region=q.region, metric=metric, stat=stat, unit=unit, better=better,
                split=q.split, load_kind=q.load_kind, n_cases=len(cases), per_case_visible=not hidden,
                ladder_step=step, truth_uncertainty_mm=uncertainty, coverage_rule=COVERAGE_RULE,
                ranked=metric not in CONTEXT_METRICS, regions=regions,
                uncertainty_note=UNCERTAINTY_NOTE.format(u=uncertainty) if uncertainty is not None else None,
                rows=fixed + rows)


# The zero field's score is known exactly from the truth: eps(x) = |u(x)|, the truth_disp statistics;
# eps_rel = 1 at every voxel; no fold and det J = 1 everywhere.
_IDENTITY_EXACT = {"eps_rel": 1.0, "eps_rel_robust": 1.0, "fold_fraction": 0.0, "sdlogj": 0.0}


def _identity_row(session: Session, cases: list[Case], region: str, metric: str, stat: str,
                  per_case: bool) -> dict | None:
    """The built-in identity row (public or released suites): what doing nothing scores, per case.

    ``eps_abs`` of the zero field is ``|u|``: its statistics are the truth_disp record that every score
    of the case carries (the same region mask), so cases no method was scored on yet are missing."""
    if not cases or metric not in ("eps_abs", *_IDENTITY_EXACT):
        return None
    if metric in _IDENTITY_EXACT:
        if stat != "mean":
            return None
        per = {c.case_id: _IDENTITY_EXACT[metric] for c in cases}
    else:
        got = dict(session.execute(
            select(LatestScore.case_id, func.max(getattr(LatestScore, stat)))
            .where(LatestScore.case_id.in_([c.id for c in cases]), LatestScore.region == region,
                   LatestScore.metric == "truth_disp").group_by(LatestScore.case_id)).all())
        per = {c.case_id: got.get(c.id) for c in cases}
    vals = [v for v in per.values() if v is not None]
    if not vals:
        return None
    mean, std = _agg(vals)
    return dict(rank=None, kind="identity", team=None, method=IDENTITY, mean=mean, std=std, display=fmt(mean, std),
                cases_scored=len(vals), cases_missing=len(cases) - len(vals), mean_runtime_s=0.0,
                cases=per if per_case else None)


def _uncertainty(cases: list[Case], region: str, unit: str, step: float | None) -> float | None:
    """Mean over the cases of ``stats.truth_uncertainty_mm[region]`` for a metric in mm; None unless
    every case records it. On a hidden suite it is rounded up to the ladder step."""
    if unit != "mm" or not cases:
        return None
    vals = [((c.stats or {}).get("truth_uncertainty_mm") or {}).get(region) for c in cases]
    if any(not isinstance(v, (int, float)) or not np.isfinite(v) for v in vals):
        return None
    u = float(np.mean(vals))
    return u if step is None else float(ladder.round_to(np.ceil(u / step) * step, step))


def _perfect_row(cases: list[Case], region: str, metric: str, stat: str, per_case: bool,
                 step: float | None) -> dict | None:
    """The truth's own inverse, from each case's recorded truth_self_score (eps_abs mean/p95/max only).
    On a hidden suite: the whole suite's mean only, rounded to the ladder step."""
    if metric != "eps_abs" or stat not in ("mean", "p95", "max") or not cases:
        return None
    per = {c.case_id: (c.truth_self_score.get(region) or {}).get(stat) for c in cases}
    vals = [v for v in per.values() if v is not None]
    if not vals:
        return None
    mean, std = _agg(vals)
    display = fmt(mean, std)
    if step is not None:
        mean, std = ladder.round_to(mean, step), None
        display = ladder.shown(mean, step)
    return dict(rank=None, kind="perfect", team=None, method=PERFECT, mean=mean, std=std, display=display,
                cases_scored=len(vals), cases_missing=len(cases) - len(vals), mean_runtime_s=None,
                cases=per if per_case else None)


def to_csv(board: dict) -> str:
    """The board as CSV; text cells that a spreadsheet would run as a formula are neutralised."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(("suite", "region", "metric", "stat", "unit") + CSV_COLUMNS)
    for r in board["rows"]:
        w.writerow([csv_cell(v) for v in [board["suite"], board["region"], board["metric"], board["stat"],
                                          board["unit"]] + ["" if r.get(c) is None else r[c] for c in CSV_COLUMNS]])
    return buf.getvalue()
