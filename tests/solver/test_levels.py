"""Discretization estimate and level selection (solver/levels.py): exact on geometric sequences, monotone in F."""
import pytest

from solver.levels import level_estimates


def _diffs(seq):
    return [{r: {"mean": v} for r, v in d.items()} for d in seq]


def test_estimate_is_exact_for_a_geometric_sequence_with_the_contraction_f():
    # errors e_k = E F^k; differences d_k = e_k - e_k+1; the estimate sums the differences still to come
    for F in (0.25, 0.5, 0.68):
        e = [0.4 * F ** k for k in range(4)]
        d = _diffs([{"prostate": e[k] - e[k + 1], "domain": 0.5 * (e[k] - e[k + 1])} for k in range(3)])
        for k in range(4):
            est = level_estimates(d, [False] * 4, k, contraction=F)
            assert est["regions"]["prostate"] == pytest.approx(e[k], rel=1e-12)
            assert est["regions"]["domain"] == pytest.approx(0.5 * e[k], rel=1e-12)
            assert est["worst_region"] == "prostate"
        assert "F/(1-F)" in level_estimates(d, [False] * 4, 3, contraction=F)["kind"]["prostate"]


def test_a_slower_contraction_never_gives_a_smaller_estimate():
    d = _diffs([{"prostate": 0.3}, {"prostate": 0.1}])
    ests = [level_estimates(d, [False] * 3, 2, contraction=F)["regions"]["prostate"] for F in (0.2, 0.5, 0.7)]
    assert ests == sorted(ests) and ests[1] == pytest.approx(0.1)
    # a coarser level carries every difference below it plus the finest level's error
    assert level_estimates(d, [False] * 3, 0, contraction=0.5)["regions"]["prostate"] == pytest.approx(0.5)


def test_local_levels_speak_for_no_region():
    d = _diffs([{"prostate": 0.8, "rectum": 0.2}, {"prostate": 0.01, "rectum": 0.0}])
    est = level_estimates(d, [False, False, True], 1, contraction=0.5)
    # a local (prostate-only) level misses the error carried in from the surroundings: not its 0.01
    assert est["regions"]["prostate"] == pytest.approx(0.8) and est["regions"]["rectum"] == pytest.approx(0.2)
    carried = level_estimates(d, [False, False, True], 2, contraction=0.5)
    assert carried["regions"] == est["regions"] and "carried" in carried["kind"]["prostate"]


def test_the_contraction_follows_the_load_type_the_region_and_the_voxel_size():
    from solver.levels import CALIBRATION, CONTRACTION, F_MAX, calibrated_voxel_mm, contraction_for
    from solver.scene import MatchLoad, PressureLoad, SurfaceLoad
    assert set(CONTRACTION) == set(CALIBRATION) == {2.0, 4.0}
    for v, tables in CONTRACTION.items():
        C = contraction_for(PressureLoad(), v)
        assert C.load_type == "pressure" and C.voxel_mm == v and C.of("prostate") == tables["pressure"]["prostate"]
        assert contraction_for(SurfaceLoad(), v).load_type == contraction_for(MatchLoad(), v).load_type == "dirichlet"
        assert C.to_dict()["voxel_mm"] == v and C.to_dict()["calibration"] == CALIBRATION[v]
        for kind, table in tables.items():
            assert all(0.0 < F <= F_MAX for F in table.values())
            C = contraction_for(PressureLoad() if kind == "pressure" else SurfaceLoad(), v)
            # a region the fit never saw gets the largest F of its load type: never a smaller error bar
            assert C.of("a-region-not-fitted") == max(table.values())
            # the regions recorded as capped are exactly those at F_MAX
            assert set(CALIBRATION[v]["capped"].get(kind, {})) == {r for r, F in table.items() if F >= F_MAX}
        # the surface data's regions contract faster than the pressure's, region by region
        assert all(tables["dirichlet"][r] < tables["pressure"][r] for r in tables["dirichlet"])
    # a voxel size takes the table fitted nearest it, by ratio
    assert [calibrated_voxel_mm(h) for h in (1.0, 2.0, 2.7, 3.0, 4.0, 8.0)] == [2.0, 2.0, 2.0, 4.0, 4.0, 4.0]


def test_each_suite_takes_the_table_of_its_voxel_size():
    from solver.levels import contraction_for, scene_voxel_mm
    from solver.suites import split_scenes
    for suite, v in (("pelvis-quick", 4.0), ("pelvis-v1", 2.0)):
        scene = split_scenes(suite, "train")[1]
        assert scene_voxel_mm(scene) == pytest.approx(v)
        assert contraction_for(scene.load, scene_voxel_mm(scene)).voxel_mm == v


def test_the_table_covers_every_scored_tissue_of_the_pelvis():
    from solver import labels as L
    from solver.levels import CONTRACTION
    from solver.suites import split_scenes
    scene = split_scenes("pelvis-quick", "train")[0]
    elastic = {L.PELVIS_LABELS[lid] for lid, m in scene.materials.items() if m.role == "elastic"
               and lid in L.PELVIS_LABELS}
    assert {"prostate", "bladder", "rectum", "levator_ani", "mesorectal_fat"} <= elastic
    for tables in CONTRACTION.values():
        for table in tables.values():
            assert elastic | {"domain"} <= set(table)


def test_each_region_uses_its_own_contraction():
    from solver.levels import Contraction
    Fs = {"prostate": 0.15, "bladder": 0.4, "domain": 0.25}
    e = {r: [0.5 * F ** k for k in range(3)] for r, F in Fs.items()}
    d = _diffs([{r: e[r][k] - e[r][k + 1] for r in Fs} for k in range(2)])
    C = Contraction("dirichlet", Fs, max(Fs.values()))
    est = level_estimates(d, [False] * 3, 2, contraction=C)
    assert est["regions"] == pytest.approx({r: e[r][2] for r in Fs}, rel=1e-12)
    # one F for all regions misses the two whose contraction differs from it
    one = level_estimates(d, [False] * 3, 2, contraction=0.25)["regions"]
    assert one["domain"] == pytest.approx(e["domain"][2]) and one["prostate"] > 1.5 * e["prostate"][2]
    assert one["bladder"] < 0.6 * e["bladder"][2]


def test_every_region_in_the_differences_gets_an_estimate():
    d = _diffs([{"domain": 0.1, "fat": 0.3, "prostate": 0.2}])
    est = level_estimates(d, [False] * 2, 1, contraction=0.5)
    assert set(est["regions"]) == {"domain", "fat", "prostate"}
    assert est["worst_region"] == "fat" and est["estimate_mm"] == pytest.approx(0.3)


def test_truth_uncertainty_is_the_largest_term_and_never_smaller_for_an_unmeasured_region():
    from solver.uncertainty import truth_uncertainty
    report = {"chosen_fine_voxels": 1.0, "levels": [
        {"fine_voxels": 2.0, "region_estimates_mm": {"domain": 9.0}},
        {"fine_voxels": 1.0, "region_estimates_mm": {"domain": 0.02, "prostate": 0.05}}]}
    box = {"regions": {"domain": {"mean": 0.03}, "prostate": {"mean": 0.001}}}
    self_score = {"domain": {"p95": 0.01}, "prostate": {"p95": 0.08}, "fat": {"p95": 0.001}}
    u, parts = truth_uncertainty(self_score, report, box, self_score)
    assert u == {"domain": pytest.approx(0.03), "prostate": pytest.approx(0.08), "fat": pytest.approx(0.05)}
    assert parts["fat"] == {"discretization": 0.05, "box": 0.03, "interpolation_p95": 0.001}
    none, _ = truth_uncertainty(["domain"], {"levels": []}, None, {})
    assert none == {"domain": None}
