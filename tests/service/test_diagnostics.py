"""Diagnostics re-score an upload under other readings and warn when one is far better."""
import numpy as np
import pytest

from service.diagnostics import diagnose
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


def test_correct_upload_gives_no_warning(truth):
    assert diagnose(truth, _w(truth), None, Declared()) == []
    assert diagnose(truth, truth.forward.astype(np.float64), None, Declared(convention="forward")) == []


def test_sign_flipped_inverse_warns_negated(truth):
    warnings = diagnose(truth, -_w(truth), None, Declared())
    assert warnings and warnings[0]["reading"] == "negated" and warnings[0]["code"] == "sign_flip_suspected"
    w = warnings[0]
    declared = score_field(truth, -_w(truth), "inverse")["domain"]["eps_abs"]["mean"]
    assert w["declared_eps_abs_mean"] == pytest.approx(declared, rel=1e-12)
    assert w["eps_abs_mean"] < 1e-4 and w["declared_eps_abs_mean"] >= 3 * w["eps_abs_mean"]
    assert {"code", "message", "reading", "eps_abs_mean", "declared_eps_abs_mean"} <= set(w)


def test_ras_components_warn_frame(truth):
    warnings = diagnose(truth, ras_to_lps(_w(truth)), None, Declared())
    assert warnings[0]["reading"] == "frame=ras"


def test_voxel_values_declared_as_mm_warn_units(truth):
    warnings = diagnose(truth, mm_to_voxel(_w(truth), truth.grid), None, Declared())
    assert warnings[0]["reading"] == "units=voxel" and warnings[0]["eps_abs_mean"] < 1e-4


def test_forward_uploaded_as_inverse_warns_convention(truth):
    warnings = diagnose(truth, truth.forward.astype(np.float64), None, Declared())
    assert warnings[0]["reading"] == "convention=forward" and warnings[0]["eps_abs_mean"] < 1e-4


def test_decimated_scoring_still_detects(truth):
    warnings = diagnose(truth, -_w(truth), None, Declared(), stride=2)
    assert warnings[0]["reading"] == "negated"
    assert diagnose(truth, _w(truth), None, Declared(), stride=2) == []


def test_reads_the_upload_when_given_a_path(truth, tmp_path):
    """The scoring orchestration passes the stored upload, not the array."""
    np.save(tmp_path / "stored", -_w(truth))
    warnings = diagnose(truth=truth, path=tmp_path / "stored.npy", filename="mine.npy", declared=Declared(),
                        scores={})
    assert warnings[0]["reading"] == "negated" and "npy" in warnings[0]["message"]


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
    assert warnings[0]["code"] == "positions_suspected" and "x + u" in warnings[0]["message"]
    assert warnings[0]["eps_abs_mean"] < 1e-4 < warnings[0]["declared_eps_abs_mean"]


@pytest.mark.parametrize("declared", [Declared(), Declared(frame="ras"), Declared(units="voxel")])
def test_components_in_reverse_order_are_named(truth, declared):
    w = _w(truth)
    stored = {"lps": w, "ras": ras_to_lps(w)}[declared.frame] if declared.units == "mm" else \
        mm_to_voxel(w, truth.grid)
    stored = stored[..., ::-1]  # (z, y, x) as stored
    canonical = ras_to_lps(stored) if declared.frame == "ras" else \
        (stored @ truth.grid.index_to_physical_matrix.T if declared.units == "voxel" else stored)
    warnings = diagnose(truth, canonical, None, declared)
    assert warnings[0]["code"] == "component_order_suspected" and "(z, y, x)" in warnings[0]["message"]
    assert warnings[0]["eps_abs_mean"] < 1e-4
