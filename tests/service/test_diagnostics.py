"""Diagnostics re-score an upload under other readings and warn when one is far better."""
import numpy as np
import pytest

from service.diagnostics import assess, diagnose
from service.ingest import Declared
from solver.bundle import BundleReader, write_bundle
from solver.fields import mm_to_voxel, ras_to_lps
from solver.scoring import CaseTruth, score_field
from tests.factories import affine_case


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    p = write_bundle(tmp_path_factory.mktemp("diag") / "c.h5", affine_case())
    with BundleReader(p) as r:
        return CaseTruth.from_bundle(r)


def _w(truth):
    return truth.inverse.astype(np.float64)


def _alts(warnings):
    """The better-reading warnings (worse_than_zero, when present, comes first)."""
    return [w for w in warnings if w["code"] != "worse_than_zero"]


def test_correct_upload_gives_no_warning(truth):
    assert diagnose(truth, _w(truth), None, Declared()) == []
    assert diagnose(truth, truth.forward.astype(np.float64), None, Declared(convention="forward")) == []


def test_sign_flipped_inverse_warns_negated(truth):
    warnings = diagnose(truth, -_w(truth), None, Declared())
    assert warnings and _alts(warnings)[0]["reading"] == "negated" and _alts(warnings)[0]["code"] == "sign_flip_suspected"
    w = _alts(warnings)[0]
    declared = score_field(truth, -_w(truth), "inverse")["domain"]["eps_abs"]["mean"]
    assert w["declared_eps_abs_mean"] == pytest.approx(declared, rel=1e-12)
    assert w["eps_abs_mean"] < 1e-4 and w["declared_eps_abs_mean"] >= 3 * w["eps_abs_mean"]
    assert {"code", "message", "reading", "eps_abs_mean", "declared_eps_abs_mean"} <= set(w)


def test_ras_components_warn_frame(truth):
    warnings = diagnose(truth, ras_to_lps(_w(truth)), None, Declared())
    assert _alts(warnings)[0]["reading"] == "frame=ras"


def test_voxel_values_declared_as_mm_warn_units(truth):
    warnings = diagnose(truth, mm_to_voxel(_w(truth), truth.grid), None, Declared())
    assert _alts(warnings)[0]["reading"] == "units=voxel" and _alts(warnings)[0]["eps_abs_mean"] < 1e-4


def test_forward_uploaded_as_inverse_warns_convention(truth):
    warnings = diagnose(truth, truth.forward.astype(np.float64), None, Declared())
    assert _alts(warnings)[0]["reading"] == "convention=forward" and _alts(warnings)[0]["eps_abs_mean"] < 1e-4


def test_declared_reading_worse_than_zero_always_warns_with_both_numbers(truth):
    """The forward field declared inverse is worse than doing nothing: said first, with both numbers."""
    a = assess(truth, truth.forward.astype(np.float64), Declared())
    w = a.warnings[0]
    assert w["code"] == "worse_than_zero" and a.declared_eps > a.zero_eps
    assert f"{a.declared_eps:.2f} mm against {a.zero_eps:.2f} mm" in w["message"]
    assert "worse than doing nothing" in w["message"] and "swap fixed and moving" in w["message"]
    # the zero field's ε at the compared voxels is |u| there (inverse convention), by definition
    u = np.linalg.norm(truth.forward.astype(np.float64), axis=-1)
    assert a.zero_eps == pytest.approx(u[truth.valid & (u > 0.5)].mean(), rel=1e-9)


def test_worse_than_zero_warns_even_when_no_reading_is_better(truth):
    """Noise: no alternative reading helps, and the declared one is worse than the zero field."""
    noise = np.random.default_rng(3).normal(scale=5.0, size=truth.inverse.shape)
    a = assess(truth, noise, Declared())
    assert [w["code"] for w in a.warnings] == ["worse_than_zero"]
    assert "If the declaration is right" in a.warnings[0]["message"]


def test_compared_voxels_are_scored_as_score_field_scores_them(truth):
    """ε at the compared voxels equals score_field's over the same voxels (domain here: all move)."""
    f = _w(truth) * 0.7
    a = assess(truth, f, Declared())
    u = np.linalg.norm(truth.forward.astype(np.float64), axis=-1)
    assert (u[truth.valid] > 0.5).all()  # so the compared voxels are the domain
    assert a.declared_eps == pytest.approx(score_field(truth, f, "inverse")["domain"]["eps_abs"]["mean"], rel=1e-9)
    assert a.n_voxels == int(truth.valid.sum())


def test_a_mildly_wrong_reading_is_caught_from_1_5x(truth):
    """An alternative about 2x better warns (the old 3x rule let it pass); 1.2x does not."""
    w = _w(truth)
    wrong = assess(truth, -0.35 * w, Declared())  # declared about 1.35|u|, negated about 0.65|u|: about 2x
    assert 1.5 < wrong.declared_eps / min(r["eps_abs_mean"] for r in wrong.readings) < 3.0
    assert "sign_flip_suspected" in [x["code"] for x in wrong.warnings]
    assert diagnose(truth, 0.6 * w, None, Declared()) == []  # poor but right: about 0.4|u| against 1.6|u| negated
    # a field that recovers a third of the motion reads better scaled by the spacing: the warning says both
    small = diagnose(truth, 0.35 * w, None, Declared())
    assert [x["code"] for x in small] == ["units_suspected"] and "only about" in small[0]["message"]


def test_reads_the_upload_when_given_a_path(truth, tmp_path):
    """The scoring orchestration passes the stored upload, not the array."""
    np.save(tmp_path / "stored", -_w(truth))
    warnings = diagnose(truth=truth, path=tmp_path / "stored.npy", filename="mine.npy", declared=Declared(),
                        scores={})
    assert _alts(warnings)[0]["reading"] == "negated" and "npy" in _alts(warnings)[0]["message"]


@pytest.mark.parametrize("declared", [Declared(), Declared(frame="ras"), Declared(units="voxel")])
def test_positions_instead_of_displacements_are_named(truth, declared):
    """y + w(y) (a coordinate map, e.g. what some tools call a deformation field) read as w."""
    positions = truth.grid.voxel_centers() + _w(truth)
    if declared.units == "voxel":  # index-space positions i + w_vox, converted as declared
        stored = truth.grid.physical_to_index(positions)
        canonical = stored @ truth.grid.index_to_physical_matrix.T
    else:
        canonical = positions  # RAS positions converted RAS -> LPS are LPS positions again
    warnings = diagnose(truth, canonical, None, declared)
    assert _alts(warnings)[0]["code"] == "positions_suspected" and "x + u" in _alts(warnings)[0]["message"]
    assert _alts(warnings)[0]["eps_abs_mean"] < 1e-4 < _alts(warnings)[0]["declared_eps_abs_mean"]


@pytest.mark.parametrize("declared", [Declared(), Declared(frame="ras"), Declared(units="voxel")])
def test_components_in_reverse_order_are_named(truth, declared):
    w = _w(truth)
    stored = {"lps": w, "ras": ras_to_lps(w)}[declared.frame] if declared.units == "mm" else \
        mm_to_voxel(w, truth.grid)
    stored = stored[..., ::-1]  # (z, y, x) as stored
    canonical = ras_to_lps(stored) if declared.frame == "ras" else \
        (stored @ truth.grid.index_to_physical_matrix.T if declared.units == "voxel" else stored)
    warnings = diagnose(truth, canonical, None, declared)
    assert _alts(warnings)[0]["code"] == "component_order_suspected" and "(z, y, x)" in _alts(warnings)[0]["message"]
    assert _alts(warnings)[0]["eps_abs_mean"] < 1e-4


def test_mm_values_declared_voxel_warn_units_with_the_size_in_words(truth):
    """mm values declared as voxels come out spacing times too large: the warning says how much."""
    from solver.fields import voxel_to_mm

    canonical = voxel_to_mm(_w(truth), truth.grid)  # ingest multiplies the (mm) values by the spacing
    warnings = _alts(diagnose(truth, canonical, None, Declared(units="voxel")))
    assert warnings[0]["reading"] == "units=mm" and warnings[0]["eps_abs_mean"] < 1e-4
    assert "moves about 2.2x as far as the motion" in warnings[0]["message"]  # spacing 2, 2, 2.5 mm
