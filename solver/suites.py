"""Named suites of cases (``physreg build-suite NAME``).

One module on purpose: the suite definitions, their seeds and the build loop share the hidden split's keying.

A suite ``NAME`` is a public training split; its hidden test split is its own suite
``NAME-test`` (the service hides a whole suite as soon as one of its cases is hidden, so the
public split stays downloadable only if the two live apart). ``physreg build-suite NAME``
builds both. Each split holds ``n_train`` / ``n_test`` anatomies (patients), and per anatomy
experiment 1 (the paper's section 3.1: bladder and rectum matched to the same patient redrawn
by the anatomy generator at a drawn day-2 filling, where this build has ``scene.MatchLoad``;
else a drawn parametric surface load), experiment 2 (bladder pressure) and the stability ladder:
surface loads at the magnitudes ``LADDER`` times the nominal one. Every case draws its own
load pattern (``solver.load_draws``) and its own acquisition noise, so no case is a rescaled
copy of another; while building, a case whose truth field correlates above ``MAX_CORRELATION``
(Pearson, ``field_correlation``) with one already built in either split gets its load drawn
again (``redrawn``; the bundle's ``stats["independence"]`` records the redraws and the largest
correlation). Case ids are ``<suite>-c<NN>-<tag>`` (NN: the anatomy's index in its split);
they carry no seed.

Seeds. Every seed (anatomy, load draw, noise) is ``case_seed(key, split, anatomy, tag,
purpose)``, a keyed BLAKE2b hash. The public split uses the empty key, so it is reproducible
from this code. The hidden split's key is derived from a secret that only the server holds:
``PHYSREG_SUITE_SECRET`` if set, else the secret stored in the existing hidden bundles
(root attribute ``suite_secret``, so ``--force`` rebuilds the same cases), else a fresh
``secrets.token_hex(32)`` drawn at build time. The secret never enters a scene, a case id,
``stats``, a log line or this function's return value; without it the public code cannot
reproduce the hidden cases.

- ``pelvis-v1``: 2 mm voxels, 96 x 72 x 88 (192 x 144 x 176 mm ROI holding all organs, 40 mm above the dome);
  uniform mesh levels 8, 4 and 2 mm at the organ and bone interfaces (16 mm far away; the 1 mm
  level listed refines only near the prostate and is skipped, solver/levels.py), whose last
  difference gives the discretization estimate (solver/levels.py ``CONTRACTION``).
- ``pelvis-quick``: 4 mm voxels, 48 x 36 x 44 over the same ROI; mesh levels 8 mm and
  4 mm (16 mm far away). The demo suite, built in minutes. Its public anatomies and loads are
  those of ``pelvis-v1`` (the public seeds do not depend on the suite's name).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .scene import GridSpec, MeshSettings, Scene, SyntheticAnatomy

log = logging.getLogger(__name__)

LADDER = (0.5, 2.0, 4.0)
SECRET_ENV = "PHYSREG_SUITE_SECRET"
MAX_CORRELATION = 0.9   # no two truth fields of a suite (both splits) correlate above this
MAX_REDRAWS = 4         # load redraws of a case before it is shipped with a warning
# experiment 1 moves the prostate as the paper's did (Table 1: about 9 to 10 mm; issue 6 asks a mean
# of 5 to 12 mm): a day-2 draw (match load) whose shipped prostate mean |u| falls outside is redrawn.
# Measured before this rule on pelvis-v1 (both splits): 7.85, 4.20, 3.66 (public), 6.27, 5.33, 6.75 mm.
EXP1_PROSTATE_MM = (5.0, 12.0)


class SuiteSecretError(ValueError):
    """The hidden split's secret is ambiguous (environment and existing bundles disagree, ...)."""


@dataclass(frozen=True)
class SuiteSpec:
    grid: GridSpec
    mesh: MeshSettings
    n_train: int = 3
    n_test: int = 3
    ladder: tuple[float, ...] = LADDER


SUITES: dict[str, SuiteSpec] = {
    "pelvis-v1": SuiteSpec(grid=GridSpec(size=(96, 72, 88), spacing=(2.0, 2.0, 2.0)),
                           mesh=MeshSettings(coarse_voxels=8, levels=[4.0, 2.0, 1.0, 0.5])),
    "pelvis-quick": SuiteSpec(grid=GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0)),
                              mesh=MeshSettings(coarse_voxels=4, levels=[2.0, 1.0])),
}


def secret_key(secret: str | None) -> bytes:
    """The BLAKE2b key of a split: empty for the public split, a hash of the secret for the hidden one."""
    return b"" if secret is None else hashlib.blake2b(secret.encode(), digest_size=32,
                                                      person=b"physreg-secret").digest()


def case_seed(key: bytes, *parts) -> int:
    """A 63-bit seed from a keyed BLAKE2b hash of ``parts`` (JSON); ``key`` from :func:`secret_key`."""
    h = hashlib.blake2b(json.dumps(list(parts)).encode(), digest_size=8, key=key, person=b"physreg-seed")
    return int.from_bytes(h.digest(), "big") >> 1


def _case_loads(rng_for, spec: SuiteSpec) -> list[tuple[str, object, dict]]:
    """(tag, load, tags) of one anatomy's cases; ``rng_for(tag)`` is the case's load generator."""
    from .load_draws import draw_day2_load, draw_pressure_load, draw_surface_load, match_available

    exp1 = draw_day2_load if match_available() else draw_surface_load  # the paper's section 3.1 where it exists
    cases = []
    for tag, draw, mag, tags in ([("exp1", exp1, 1.0, {"experiment": "exp1", "ladder_scale": 1.0}),
                                  ("exp2", draw_pressure_load, 1.0, {"experiment": "exp2"})]
                                 + [(f"ladder-x{s:g}", draw_surface_load, s, {"experiment": "exp1", "ladder_scale": s})
                                    for s in spec.ladder]):
        load, drawn = draw(rng_for(tag), magnitude=mag)
        cases.append((tag, load, {**tags, **drawn}))
    return cases


def split_scenes(name: str, split: str, secret: str | None = None) -> list[Scene]:
    """The scenes of one split of suite ``name``; ``secret`` keys the hidden ``test`` split's seeds."""
    spec = SUITES[name]
    hidden = split == "test"
    key = secret_key(secret if hidden else None)
    suite = f"{name}-test" if hidden else name
    out = []
    for k in range(spec.n_test if hidden else spec.n_train):
        common = dict(suite=suite, split=split, visibility="hidden" if hidden else "public",
                      anatomy=SyntheticAnatomy(seed=case_seed(key, split, k, "anatomy")),
                      grid=spec.grid, mesh=spec.mesh)

        def rng_for(tag, k=k):
            return np.random.default_rng(case_seed(key, split, k, tag, "load"))

        for tag, load, tags in _case_loads(rng_for, spec):
            out.append(Scene(name=f"{suite} case {k:02d} {tag}", case_id=f"{suite}-c{k:02d}-{tag}", load=load,
                             tags={**tags, "anatomy": k, "case": tag, "draw": 0},
                             seed=case_seed(key, split, k, tag, "noise"), **common))
    return out


def redrawn(sc: Scene, draw: int, secret: str | None = None) -> Scene:
    """``sc`` with its load drawn again (draw ``draw`` > 0 of its case, same magnitude), all else kept."""
    from .load_draws import draw_for

    key = secret_key(secret if sc.split == "test" else None)
    rng = np.random.default_rng(case_seed(key, sc.split, int(sc.tags["anatomy"]), str(sc.tags["case"]), "load", draw))
    load, drawn = draw_for(sc.load.kind)(rng, magnitude=sc.load.scale)
    return sc.model_copy(update={"load": load, "tags": {**sc.tags, **drawn, "draw": draw}})


def suite_scenes(name: str, secret: str | None = None) -> list[Scene]:
    """Every scene of suite ``name``: its public split, then its hidden ``-test`` split.

    Without ``secret`` the hidden scenes are keyed by a fresh random secret: their ids and
    structure are right, their content is not reproducible (as for anyone without the secret).
    """
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; known suites: {', '.join(sorted(SUITES))}")
    return split_scenes(name, "train") + split_scenes(name, "test", secret or secrets.token_hex(32))


def resolve_secret(hidden_dir: Path, force: bool) -> tuple[str, str]:
    """(secret, where it came from) for the hidden split whose bundles live in ``hidden_dir``.

    ``PHYSREG_SUITE_SECRET`` wins; else the one secret stored in the existing bundles; else a
    fresh ``secrets.token_hex(32)``. Without ``force`` (existing bundles are kept), bundles
    without a secret or with another one than the environment's would mix two keyings: refused.
    """
    from .bundle import read_suite_secret

    env = os.environ.get(SECRET_ENV) or None
    existing = sorted(hidden_dir.glob("*.h5")) if hidden_dir.is_dir() else []
    stored = [read_suite_secret(p) for p in existing]
    found = {s for s in stored if s}
    if not force and None in stored:
        raise SuiteSecretError(f"{hidden_dir.name}: {stored.count(None)} existing bundle(s) carry no secret "
                               "(they are reproducible from the public code); rebuild with --force")
    if env is not None:
        if not force and found - {env}:
            raise SuiteSecretError(f"{hidden_dir.name}: {SECRET_ENV} differs from the secret of the existing "
                                   "bundles; unset it, or rebuild them all with --force")
        return env, "environment"
    if len(found) > 1:
        raise SuiteSecretError(f"{hidden_dir.name}: the existing bundles carry {len(found)} different secrets; "
                               f"set {SECRET_ENV} and rebuild with --force")
    if found:
        return found.pop(), "existing bundles"
    return secrets.token_hex(32), "drawn"


def field_correlation(a: np.ndarray, a_valid: np.ndarray, b: np.ndarray, b_valid: np.ndarray) -> float:
    """Pearson correlation of two displacement fields (Z,Y,X,3) over the voxels valid in both.

    The three components of every common voxel form one sample vector per field; a rescaled
    copy gives 1, an unrelated field about 0. NaN if fewer than two common voxels.
    """
    m = np.asarray(a_valid, bool) & np.asarray(b_valid, bool)
    if m.sum() < 2:
        return float("nan")
    x = np.asarray(a, np.float64)[m].ravel()
    y = np.asarray(b, np.float64)[m].ravel()
    return float(np.corrcoef(x, y)[0, 1])


def default_out_dir() -> Path:
    """Where cases are written: ``$PHYSREG_DATA_DIR/cases`` (``./data/cases`` if unset)."""
    return Path(os.environ.get("PHYSREG_DATA_DIR", "./data")) / "cases"


def motion_in_range(sc: Scene, stats: dict) -> bool:
    """Whether a case's prostate motion is what its experiment asks: for experiment 1 (a match load),
    a prostate mean |u| within ``EXP1_PROSTATE_MM``; any motion for the other cases."""
    if getattr(sc.load, "kind", None) != "match":
        return True
    u = stats.get("prostate_mean_displacement_mm")
    return u is not None and EXP1_PROSTATE_MM[0] <= u <= EXP1_PROSTATE_MM[1]


def _draw_of(entry: str) -> int | None:
    """The draw index of an ``unsolvable_draws`` entry ("draw 3: Newton did not converge ..."), else None."""
    head = str(entry).split(":", 1)[0].split()
    return int(head[1]) if len(head) == 2 and head[0] == "draw" and head[1].isdigit() else None


def simulate_independent(sc: Scene, secret: str | None, accepted: dict, known_unsolvable=(),
                         known_out_of_range=(), known_correlated=()):
    """Simulate ``sc``; while its field correlates above ``MAX_CORRELATION`` with an accepted case's,
    its prostate motion is outside its experiment's range (``motion_in_range``), or its drawn data
    fold elements that no model can unfold (FoldedFieldError, NewtonError), redraw its load (at most
    ``MAX_REDRAWS`` times). Returns (CaseBundle, scene used).

    When no draw meets both rules, the solvable draw that best does is shipped (motion in range
    first, then the lowest largest correlation), with a warning (``stats["independence"]["shipped_draw"]``);
    when no draw is solvable, the last error is raised. ``accepted``: case id -> (forward (Z,Y,X,3), valid (Z,Y,X)) of the cases built
    so far; the caller adds this one. ``known_unsolvable``: the ``unsolvable_draws`` entries of an earlier
    attempt at this scene (a rebuild for independence): those draws are not solved again, their entries
    are kept as they were (a draw's solvability does not depend on the cases it is compared with).
    ``known_out_of_range``: that attempt's ``out_of_range_draws``, [draw, prostate mean mm] pairs: a
    draw whose motion is out of range ships only when no draw moves in range, so those draws are solved
    again only then (their correlations, which depend on the cases compared with, read None until so).
    ``known_correlated``: [draw, correlation, case id, prostate mean mm] of the draw that attempt shipped
    and the coordinator found correlated above ``MAX_CORRELATION`` with an earlier case (the reason for
    the rebuild; ``accepted`` holds that case): its field is the same in the rebuild, so it cannot meet
    the rule and is not solved again unless no draw meets both rules (then it is, and the rebuild ships
    what a rebuild without that knowledge ships). Listed in ``stats.independence.known_correlated_draws``.
    """
    from .hyperelastic import FoldedFieldError
    from .newton import NewtonError
    from .pipeline import simulate

    unsolvable = []  # draws whose data no model solves without folding: redrawn like correlated ones
    best, error, tried, motion, out_of_range = None, None, {}, {}, {}
    known = {d: e for e in known_unsolvable if (d := _draw_of(e)) is not None}
    skipped = {int(d): float(m) for d, m in known_out_of_range}
    correlated = {int(d): (float(c), str(w), mm) for d, c, w, mm in known_correlated}

    def attempt(draw):
        nonlocal best
        cand = sc if draw == 0 else redrawn(sc, draw, secret)
        case = simulate(cand, progress=False).case
        corr = {cid: field_correlation(case.forward, case.valid, f, v) for cid, (f, v) in accepted.items()}
        worst = max(corr, key=corr.get) if corr else None
        top = corr[worst] if worst else float("-inf")
        moves = motion_in_range(cand, case.stats)
        tried[draw] = round(top, 4) if worst else None
        motion[draw] = round(float(case.stats.get("prostate_mean_displacement_mm") or 0.0), 3)
        if not moves:
            out_of_range[draw] = motion[draw]
        if best is None or (not moves, top, draw) < (not best[6], best[0], best[1]):
            best = (top, draw, case, cand, corr, worst, moves)
        return top, worst, moves

    for draw in range(MAX_REDRAWS + 1):
        if draw in known:
            log.info("case %s (draw %d) is known not to solve (an earlier attempt): drawing its load again",
                     sc.case_id, draw)
            unsolvable.append(known[draw])
            error = NewtonError(known[draw], {})
            continue
        if draw in skipped:
            log.info("case %s (draw %d) is known to move the prostate %.2f mm, outside %s (an earlier attempt): "
                     "drawing its load again", sc.case_id, draw, skipped[draw], EXP1_PROSTATE_MM)
            tried[draw], motion[draw] = None, round(skipped[draw], 3)
            out_of_range[draw] = motion[draw]
            continue
        if draw in correlated:
            c, with_case, mm = correlated[draw]
            log.info("case %s (draw %d) is known to correlate %.3f with %s (an earlier attempt): drawing its load "
                     "again", sc.case_id, draw, c, with_case)
            tried[draw] = None
            if mm is not None:
                motion[draw] = round(float(mm), 3)
            continue
        try:
            top, worst, moves = attempt(draw)
        except (FoldedFieldError, NewtonError) as exc:
            log.info("case %s (draw %d) cannot be solved without folding (%s): drawing its load again",
                     sc.case_id, draw, type(exc).__name__)
            unsolvable.append(f"draw {draw}: {exc}")
            error = exc
            continue
        if top <= MAX_CORRELATION and moves:
            break
        if not moves:
            log.info("case %s (draw %d) moves the prostate %.2f mm, outside %s: drawing its load again",
                     sc.case_id, draw, motion[draw], EXP1_PROSTATE_MM)
        else:
            log.info("case %s (draw %d) correlates %.3f with %s: drawing its load again", sc.case_id, draw, top, worst)

    def solve_again(draws, why):  # draws an earlier attempt solved, which may ship after all
        nonlocal error
        for k in draws:
            log.info("case %s: %s; solving draw %d again", sc.case_id, why, k)
            try:
                attempt(k)
            except (FoldedFieldError, NewtonError) as exc:
                log.warning("case %s (draw %d), solved by an earlier attempt, did not solve again: %s",
                            sc.case_id, k, exc)
                error = exc

    if best is None or not best[6]:
        solve_again(sorted(d for d in skipped if d <= draw), "no draw moves the prostate in range")
    if best is None or not best[6] or best[0] > MAX_CORRELATION:
        solve_again(sorted(d for d in correlated if d <= draw and d not in skipped), "no draw meets both rules")
    if best is None:
        raise error
    top, shipped, case, cand, corr, worst, moves = best
    case.stats["independence"] = {"threshold": MAX_CORRELATION, "redraws": draw, "shipped_draw": shipped,
                                  "max_correlation_with": worst, "max_correlation": corr[worst] if worst else None,
                                  "compared_with": len(corr),
                                  "draw_max_correlations": [tried[k] for k in sorted(tried)],
                                  "draw_prostate_mean_mm": [motion[k] for k in sorted(motion)],
                                  "unsolvable_draws": unsolvable,
                                  "out_of_range_draws": [[k, out_of_range[k]] for k in sorted(out_of_range)],
                                  "known_correlated_draws": [[k, *correlated[k][:2]] for k in sorted(correlated)]}
    if not moves:
        lo, hi = EXP1_PROSTATE_MM
        case.stats.setdefault("warnings", []).append(
            f"no solvable draw moves the prostate a mean of {lo:g} to {hi:g} mm "
            f"(draws: {[motion[k] for k in sorted(motion)]} mm); "
            f"draw {shipped} is shipped")
    if worst is not None and top > MAX_CORRELATION:
        case.stats.setdefault("warnings", []).append(
            f"field correlates {top:.3f} with {worst} after {MAX_REDRAWS} redraws (the least correlated "
            f"of the {len(tried)} solvable draws, draw {shipped}, is shipped)")
        log.warning("case %s: every draw correlates above %.2f; shipping draw %d (%.3f with %s)", sc.case_id,
                    MAX_CORRELATION, shipped, top, worst)
    return case, cand


def _remember(accepted: dict, path: Path) -> None:
    """Add an existing bundle's truth field to the cases new ones are compared with (unreadable: skipped)."""
    from .bundle import BundleError, BundleReader

    try:
        with BundleReader(path) as b:
            accepted[b.case_id] = (b.array("truth/forward"), b.array("truth/valid").astype(bool))
    except (BundleError, OSError, KeyError):
        log.warning("%s: unreadable, not compared for independence", path.name)


def build_one(sc: Scene, out_dir: Path, secret: str | None, accepted: dict, path: Path | None = None,
              known_unsolvable=(), known_out_of_range=(), known_correlated=()) -> Path:
    """Simulate ``sc`` (load redrawn while it correlates with ``accepted``) and write its bundle atomically
    to ``path`` (default ``<out_dir>/<suite>/<case_id>.h5``); ``accepted`` gains this case's field.
    ``known_unsolvable``, ``known_out_of_range``, ``known_correlated``: as for :func:`simulate_independent`."""
    from .bundle import write_bundle
    from .pipeline import bundle_path

    case, sc = simulate_independent(sc, secret, accepted, known_unsolvable, known_out_of_range, known_correlated)
    accepted[sc.case_id] = (case.forward, case.valid)
    if sc.visibility == "hidden":
        case.suite_secret = secret
        # stats are copied into the service's database: no seed there (the scene keeps it, in the bundle)
        case.stats["anatomy"] = {k: v for k, v in (case.stats.get("anatomy") or {}).items() if k != "seed"}
    path = write_bundle(path or bundle_path(out_dir, sc), case)
    log.info("wrote %s (%.1f s, %d dof)", path, case.stats["timings"]["total"], case.stats["dof"])
    return path


def build_suite(name: str, out_dir: str | Path | None = None, force: bool = False, progress: bool = True,
                public_only: bool = False) -> dict:
    """Build suite ``name`` and its hidden ``-test`` split into ``out_dir/<suite>/<case_id>.h5``.

    Existing bundles are skipped unless ``force``. The returned summary names where the hidden
    split's secret came from (``secret_source``), never the secret. ``public_only`` builds the public
    split alone: the same bundles as a full build, since the public cases are built first and their
    independence redraws compare them with each other only.
    """
    from tqdm import tqdm

    from .pipeline import bundle_path
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; known suites: {', '.join(sorted(SUITES))}")
    out_dir = Path(out_dir) if out_dir else default_out_dir()
    if public_only:
        secret, source = None, "not built (public split only)"
    else:
        secret, source = resolve_secret(out_dir / f"{name}-test", force)
    log.info("hidden split %s-test: secret %s", name, source)
    scenes = split_scenes(name, "train") + ([] if public_only else split_scenes(name, "test", secret))
    from .hyperelastic import FoldedFieldError
    from .newton import NewtonError

    built, skipped, failed, beyond = [], [], [], []
    accepted: dict = {}  # case id -> (forward, valid) of the suite's cases so far (both splits)
    t0 = time.perf_counter()
    for sc in tqdm(scenes, desc=name, unit="case", disable=not progress):
        path = bundle_path(out_dir, sc)
        if path.exists() and not force:
            skipped.append(sc.case_id)
            _remember(accepted, path)
            continue
        t = time.perf_counter()
        try:
            build_one(sc, out_dir, secret, accepted)
        except (FoldedFieldError, NewtonError) as exc:
            if not is_upper_ladder_rung(sc):
                log.exception("case %s failed", sc.case_id)
                failed.append({"case_id": sc.case_id, "error": f"{type(exc).__name__}: {exc}"})
                continue
            # The ladder ends where the model stops being honest: a rung whose every drawn load folds
            # elements that no model can unfold is left out, and the summary says so and why.
            log.warning("case %s left out: past where the model is honest (%s)", sc.case_id, type(exc).__name__)
            beyond.append({"case_id": sc.case_id, "reason": f"{type(exc).__name__}: {exc}"})
            continue
        except Exception as exc:  # keep building the rest; report it
            log.exception("case %s failed", sc.case_id)
            failed.append({"case_id": sc.case_id, "error": f"{type(exc).__name__}: {exc}"})
            continue
        built.append({"case_id": sc.case_id, "path": str(path), "time_s": time.perf_counter() - t})
    return {"suite": name, "out": str(out_dir), "suites": sorted({sc.suite for sc in scenes}),
            "n_cases": len(scenes), "built": built, "secret_source": source,
            "skipped": skipped, "failed": failed, "beyond_model": beyond, "time_s": time.perf_counter() - t0}


def is_upper_ladder_rung(sc: Scene) -> bool:
    """A stability-ladder case above the nominal magnitude (x2, x4): the rungs that may pass the model's limit."""
    tags = sc.tags or {}
    return str(sc.case_id).rsplit("-", 1)[-1].startswith("x") and float(tags.get("ladder_scale", 1.0)) > 1.0


def build_suite_command(args, builder=None) -> int:
    """``physreg build-suite NAME [--out DIR] [--force] [--public-only] [--json]``; ``builder`` (default :func:`build_suite`)
    has its signature, e.g. ``build_coordinator.build_suite_distributed`` for ``--distributed``."""
    extra = {"public_only": True} if getattr(args, "public_only", False) else {}
    try:
        res = (builder or build_suite)(args.name, args.out, force=args.force, progress=True, **extra)
    except (KeyError, SuiteSecretError) as exc:
        sys.stderr.write(f"error: {exc.args[0]}\n")
        return 2
    if args.json:
        sys.stdout.write(json.dumps(res, sort_keys=True) + "\n")
    else:
        print(f"{res['suite']}: {len(res['built'])} built, {len(res['skipped'])} skipped (exist; --force rebuilds), "
              f"{len(res['failed'])} failed, {res['time_s']:.1f} s -> {res['out']} ({', '.join(res['suites'])}; "
              f"hidden split's secret: {res['secret_source']})")
        for f in res["failed"]:
            print(f"failed: {f['case_id']}: {f['error']}")
        for f in res["beyond_model"]:
            print(f"left out (past where the model is honest): {f['case_id']}: {f['reason']}")
        for suite, path in sorted(res.get("manifests", {}).items()):
            print(f"registered {suite}: {path}")
    return 1 if res["failed"] else 0
