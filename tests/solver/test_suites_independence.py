"""Cases of a suite are independent: no two truth fields correlate above 0.9, across both splits.

The public split's draws do not depend on the suite's grid (solver.suites), so a suite of three
anatomies on a small 4 mm ROI with one mesh level simulates the very loads and anatomies of the
public pelvis-quick / pelvis-v1 split, fast, through the procedure build_suite ships them with
(a case too close to an earlier one gets its load drawn again). Its hidden split is keyed by a
secret of this test's own (any secret draws other patients and loads of the same kind).
"""
import itertools

import numpy as np
import pytest

from solver import suites
from solver.scene import GridSpec, MeshSettings

MAX_CORRELATION = 0.9
TEST_SECRET = "independence-test-secret"   # this test's hidden split only; not a server's


@pytest.fixture(scope="module")
def fields():
    spec = suites.SuiteSpec(grid=GridSpec(size=(40, 30, 36), spacing=(4.0, 4.0, 4.0)),
                            mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False),
                            n_train=3, n_test=3)
    mp = pytest.MonkeyPatch()
    mp.setitem(suites.SUITES, "tiny", spec)
    try:
        public = suites.split_scenes("tiny", "train")
        scenes = public + suites.split_scenes("tiny", "test", TEST_SECRET)
    finally:
        mp.undo()
    assert [(s.anatomy, s.load, s.seed) for s in public] == \
        [(s.anatomy, s.load, s.seed) for s in suites.split_scenes("pelvis-quick", "train")]
    out, accepted = {}, {}
    from solver.hyperelastic import FoldedFieldError
    from solver.newton import NewtonError

    for sc in scenes:
        try:
            case, used = suites.simulate_independent(sc, TEST_SECRET if sc.split == "test" else None, accepted)
        except (FoldedFieldError, NewtonError):
            assert suites.is_upper_ladder_rung(sc), sc.case_id  # as build_suite: only upper rungs may drop out
            continue
        accepted[used.case_id] = (case.forward, case.valid)
        out[used.case_id] = case
    return out


def test_field_correlation_is_pearson():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, 5, 6, 3))
    v = np.ones((4, 5, 6), bool)
    assert suites.field_correlation(a, v, 2.5 * a, v) == pytest.approx(1.0)
    assert suites.field_correlation(a, v, -a, v) == pytest.approx(-1.0)
    assert abs(suites.field_correlation(a, v, rng.standard_normal(a.shape), v)) < 0.1


def test_no_two_cases_correlate_above_threshold(fields):
    corr = {(i, j): suites.field_correlation(fields[i].forward, fields[i].valid, fields[j].forward, fields[j].valid)
            for i, j in itertools.combinations(sorted(fields), 2)}
    worst = max(corr, key=corr.get)
    # 30 scenes; at most the upper ladder rungs past the model's limit drop out (the fixture checks which)
    assert 24 <= len(fields) <= 30 and corr[worst] < MAX_CORRELATION, (worst, corr[worst])
    assert {"tiny-c00-exp1", "tiny-c01-exp2", "tiny-c02-exp1", "tiny-test-c00-exp1", "tiny-test-c02-exp1"} <= set(fields)
    # across the splits too: every hidden exp1 against every public one (pelvis-v1's hidden exp1 did not, once)
    exp1 = lambda split: [c for c in fields if c.endswith("-exp1") and c.startswith("tiny-test") == split]  # noqa: E731
    cross = [corr[tuple(sorted((a, b)))] for a in exp1(True) for b in exp1(False)]
    assert len(cross) == 9 and max(cross) < MAX_CORRELATION, cross
    for case in fields.values():  # what each case records about it
        ind = case.stats["independence"]
        assert ind["threshold"] == MAX_CORRELATION and ind["redraws"] <= suites.MAX_REDRAWS
        assert ind["max_correlation"] is None or ind["max_correlation"] <= MAX_CORRELATION
    exp1 = [c for c in fields.values() if c.case_id.endswith("-exp1")]
    moved = [c.stats["prostate_mean_displacement_mm"] for c in exp1]
    assert len(exp1) == 6 and all(suites.EXP1_PROSTATE_MM[0] <= u <= suites.EXP1_PROSTATE_MM[1] for u in moved), moved
    # the redraw is what keeps it so: a load drawn again is another load
    sc = suites.split_scenes("pelvis-quick", "train")[0]
    assert suites.redrawn(sc, 1).load != sc.load and suites.redrawn(sc, 1).tags["draw"] == 1
    assert suites.redrawn(sc, 1) == suites.redrawn(sc, 1)


def test_every_case_has_its_own_noise_and_moves(fields):
    # same anatomy, other case: same noise-free anatomy, different acquisition noise realisations
    a, b = fields["tiny-c00-exp1"], fields["tiny-c00-exp2"]
    assert np.array_equal(a.reference_labels, b.reference_labels)
    dn = (a.reference_image - b.reference_image)[a.reference_labels == 1]
    assert dn.std() > 5.0  # two independent 8 HU noise fields: std ~ 11 HU
    for case in fields.values():
        u = np.linalg.norm(case.forward, axis=-1)[case.valid]
        assert (u > 1.0).any(), case.case_id


def test_when_every_draw_correlates_the_least_correlated_solvable_draw_is_shipped(monkeypatch):
    """Draws are simulated until one correlates at most 0.9 with the cases already built. When none
    does, the draw with the lowest largest correlation is shipped (not the last one), with a warning;
    an unsolvable draw is skipped; with no solvable draw the error is raised."""
    from types import SimpleNamespace

    from solver import pipeline
    from solver.newton import NewtonError

    rng = np.random.default_rng(5)
    base = rng.standard_normal((6, 5, 4, 3))
    valid = np.ones((6, 5, 4), bool)
    noise = rng.standard_normal((suites.MAX_REDRAWS + 1, 6, 5, 4, 3))

    def field_with(c, k):  # correlation about c with base
        return c * base + np.sqrt(1.0 - c * c) * noise[k]

    def run(targets, motions=None):
        def fake(scene, progress=False):
            k = scene.tags["draw"]
            if targets[k] is None:
                raise NewtonError("no", {})
            stats = {"prostate_mean_displacement_mm": 7.0 if motions is None else motions[k]}
            return SimpleNamespace(case=SimpleNamespace(forward=field_with(targets[k], k), valid=valid, stats=stats))
        monkeypatch.setattr(pipeline, "simulate", fake)
        sc = suites.split_scenes("pelvis-quick", "train")[0]
        return suites.simulate_independent(sc, None, {"earlier": (base, valid)})

    case, used = run([0.97, None, 0.93, 0.99, 0.96])
    ind = case.stats["independence"]
    assert used.tags["draw"] == 2 and ind["shipped_draw"] == 2 and ind["redraws"] == suites.MAX_REDRAWS
    assert ind["max_correlation"] == pytest.approx(min(c for c in ind["draw_max_correlations"]), abs=1e-4)
    assert 0.9 < ind["max_correlation"] < 0.96 and len(ind["unsolvable_draws"]) == 1
    assert any("draw 2, is shipped" in w for w in case.stats["warnings"])
    case, used = run([0.99, 0.2, 0.97, 0.99, 0.99])          # a passing draw ends the search
    assert used.tags["draw"] == 1 and case.stats["independence"]["redraws"] == 1 and "warnings" not in case.stats
    with pytest.raises(NewtonError):
        run([None] * (suites.MAX_REDRAWS + 1))
    # experiment 1 (c00-exp1 is a day-2 match) also needs the paper's prostate motion, 5 to 12 mm mean
    lo, hi = suites.EXP1_PROSTATE_MM
    assert (lo, hi) == (5.0, 12.0)
    case, used = run([0.2, 0.1, 0.3, 0.2, 0.2], motions=[3.0, 12.5, 6.0, 8.0, 9.0])
    ind = case.stats["independence"]
    assert used.tags["draw"] == 2 and ind["draw_prostate_mean_mm"] == [3.0, 12.5, 6.0] and "warnings" not in case.stats
    # no draw moves enough: the least correlated of them ships, with a warning naming the motions
    case, used = run([0.2, 0.1, 0.3, 0.2, 0.25], motions=[3.0, 4.0, 2.0, 4.5, 1.0])
    assert used.tags["draw"] == 1 and any("moves the prostate" in w for w in case.stats["warnings"])
    # a draw in range wins over a less correlated one out of range, even above the threshold
    case, used = run([0.95, 0.2, 0.93, 0.99, 0.97], motions=[6.0, 3.0, 7.0, 8.0, 6.5])
    assert used.tags["draw"] == 2


def test_a_rebuild_does_not_solve_the_draws_known_not_to(monkeypatch):
    """A case built again for independence is given the unsolvable draws of its first attempt: those draws
    are not simulated again and keep their entries, so its stats are those of a one-process build."""
    from types import SimpleNamespace

    from solver import pipeline
    from solver.newton import NewtonError

    rng = np.random.default_rng(7)
    base, valid = rng.standard_normal((6, 5, 4, 3)), np.ones((6, 5, 4), bool)
    solved = []

    def fake(scene, progress=False):
        k = scene.tags["draw"]
        solved.append(k)
        if k == 0:
            raise NewtonError("Newton did not converge: reached load 0.97 of 1", {})
        return SimpleNamespace(case=SimpleNamespace(forward=rng.standard_normal((6, 5, 4, 3)), valid=valid,
                                                    stats={"prostate_mean_displacement_mm": 7.0}))

    monkeypatch.setattr(pipeline, "simulate", fake)
    sc = suites.split_scenes("pelvis-quick", "train")[0]
    first, _ = suites.simulate_independent(sc, None, {})
    assert solved == [0, 1] and first.stats["independence"]["shipped_draw"] == 1
    known = first.stats["independence"]["unsolvable_draws"]
    assert known == ["draw 0: Newton did not converge: reached load 0.97 of 1"]
    solved.clear()
    again, used = suites.simulate_independent(sc, None, {"earlier": (base, valid)}, known_unsolvable=known)
    assert solved == [1] and used.tags["draw"] == 1
    assert again.stats["independence"]["unsolvable_draws"] == known
    assert suites._draw_of("draw 12: x") == 12 and suites._draw_of("no draw here") is None


def test_a_rebuild_does_not_solve_again_the_draws_known_to_move_out_of_range(monkeypatch):
    """Experiment 1's draws that moved the prostate out of range in the first attempt are not solved again
    in a rebuild for independence while another draw may move in range; when none does, they are solved
    after all, and the rebuild ships what a rebuild without that knowledge ships."""
    from types import SimpleNamespace

    from solver import pipeline

    rng = np.random.default_rng(11)
    base, valid = rng.standard_normal((6, 5, 4, 3)), np.ones((6, 5, 4), bool)
    noise = rng.standard_normal((suites.MAX_REDRAWS + 1, 6, 5, 4, 3))
    corr = [0.5, 0.2, 0.6, 0.3, 0.4]
    solved = []

    def fake_with(motions):
        def fake(scene, progress=False):
            k = scene.tags["draw"]
            solved.append(k)
            c = corr[k]
            field = c * base + np.sqrt(1 - c * c) * noise[k]
            return SimpleNamespace(case=SimpleNamespace(forward=field, valid=valid,
                                                        stats={"prostate_mean_displacement_mm": motions[k]}))
        return fake

    sc = suites.split_scenes("pelvis-quick", "train")[0]
    assert sc.load.kind == "match"
    monkeypatch.setattr(pipeline, "simulate", fake_with([3.0, 12.5, 6.0, 7.0, 8.0]))
    first, _ = suites.simulate_independent(sc, None, {})
    ind = first.stats["independence"]
    assert solved == [0, 1, 2] and ind["shipped_draw"] == 2 and ind["out_of_range_draws"] == [[0, 3.0], [1, 12.5]]
    solved.clear()
    again, used = suites.simulate_independent(sc, None, {"earlier": (base, valid)},
                                              known_out_of_range=ind["out_of_range_draws"])
    ind2 = again.stats["independence"]
    assert solved == [2] and used.tags["draw"] == 2 and ind2["out_of_range_draws"] == ind["out_of_range_draws"]
    assert ind2["draw_prostate_mean_mm"] == [3.0, 12.5, 6.0] and ind2["draw_max_correlations"][:2] == [None, None]
    # no draw in range: the known ones are solved after all, and the least correlated of all ships
    monkeypatch.setattr(pipeline, "simulate", fake_with([3.0, 4.0, 2.0, 4.5, 1.0]))
    solved.clear()
    first, _ = suites.simulate_independent(sc, None, {})
    known = first.stats["independence"]["out_of_range_draws"]
    assert [k for k, _ in known] == [0, 1, 2, 3, 4]
    plain, used_plain = suites.simulate_independent(sc, None, {"earlier": (base, valid)})
    solved.clear()
    again, used = suites.simulate_independent(sc, None, {"earlier": (base, valid)}, known_out_of_range=known)
    assert solved == [0, 1, 2, 3, 4] and used.tags["draw"] == used_plain.tags["draw"] == 1
    for key in ("shipped_draw", "draw_max_correlations", "draw_prostate_mean_mm", "out_of_range_draws"):
        assert again.stats["independence"][key] == plain.stats["independence"][key], key
    assert again.stats["warnings"] == plain.stats["warnings"]


def test_a_rebuild_does_not_solve_again_the_draw_found_correlated(monkeypatch):
    """The draw a first attempt shipped, which the coordinator found correlated with an earlier case, is not
    solved again in the rebuild while another draw may meet both rules; when none does, it is solved after
    all, and the rebuild ships what a rebuild without that knowledge ships."""
    from types import SimpleNamespace

    from solver import pipeline

    rng = np.random.default_rng(12)
    base, valid = rng.standard_normal((12, 10, 8, 3)), np.ones((12, 10, 8), bool)
    noise = rng.standard_normal((suites.MAX_REDRAWS + 1, 12, 10, 8, 3))
    solved = []

    def fake_with(corr):
        def fake(scene, progress=False):
            k = scene.tags["draw"]
            solved.append(k)
            field = corr[k] * base + np.sqrt(1 - corr[k] ** 2) * noise[k]
            return SimpleNamespace(case=SimpleNamespace(forward=field, valid=valid,
                                                        stats={"prostate_mean_displacement_mm": 6.0 + k}))
        return fake

    sc = suites.split_scenes("pelvis-quick", "train")[0]
    earlier = {"earlier": (base, valid)}
    for corr, ships in (([0.97, 0.2, 0.6, 0.3, 0.4], 1), ([0.92, 0.99, 0.96, 0.98, 0.995], 0)):
        monkeypatch.setattr(pipeline, "simulate", fake_with(corr))
        solved.clear()
        first, _ = suites.simulate_independent(sc, None, {})       # compared with nothing: draw 0 ships
        assert solved == [0] and first.stats["independence"]["shipped_draw"] == 0
        c0 = suites.field_correlation(first.forward, first.valid, base, valid)
        assert c0 > suites.MAX_CORRELATION                            # the coordinator's reason to rebuild
        plain, used_plain = suites.simulate_independent(sc, None, dict(earlier))
        solved.clear()
        again, used = suites.simulate_independent(sc, None, dict(earlier),
                                                  known_correlated=[[0, round(c0, 4), "earlier", 6.0]])
        assert used.tags["draw"] == used_plain.tags["draw"] == ships
        assert solved == ([1] if ships == 1 else [1, 2, 3, 4, 0])
        ind, ind_plain = again.stats["independence"], plain.stats["independence"]
        assert ind["known_correlated_draws"] == [[0, round(c0, 4), "earlier"]]
        assert ind["draw_prostate_mean_mm"] == ind_plain["draw_prostate_mean_mm"]
        assert ind["shipped_draw"] == ind_plain["shipped_draw"] == ships
        assert ind["max_correlation"] == ind_plain["max_correlation"]
        if ships == 0:  # nothing met the rule: every draw solved, the same figures and warning as a plain rebuild
            assert ind["draw_max_correlations"] == ind_plain["draw_max_correlations"]
            assert again.stats["warnings"] == plain.stats["warnings"]
        else:
            assert ind["draw_max_correlations"][0] is None


def test_only_experiment_1_has_a_motion_range():
    exp1, exp2 = suites.split_scenes("pelvis-quick", "train")[:2]
    assert exp1.load.kind == "match" and exp2.load.kind == "pressure"
    assert suites.motion_in_range(exp1, {"prostate_mean_displacement_mm": 5.0})
    assert not suites.motion_in_range(exp1, {"prostate_mean_displacement_mm": 4.99})
    assert not suites.motion_in_range(exp1, {"prostate_mean_displacement_mm": 12.01})
    assert not suites.motion_in_range(exp1, {})
    assert suites.motion_in_range(exp2, {"prostate_mean_displacement_mm": 0.3})
