"""Bundle round trip and the scoring metrics on analytic truth fields."""
import json

import h5py
import numpy as np
import pytest

from solver.bundle import (FORMAT_VERSION, BundleError, BundleReader, export_public_nifti, read_bundle,
                           write_bundle)
from solver.fields import norm
from solver.grid import Grid
from solver.scoring import CaseTruth, score_field, truth_self_score
from tests.factories import affine_case


def test_bundle_round_trip(tmp_path):
    case = affine_case()
    p = write_bundle(tmp_path / "test" / "affine-1.h5", case)
    back = read_bundle(p)
    assert back.grid == case.grid
    assert back.labels_table == case.labels_table
    assert back.material_table == case.material_table
    np.testing.assert_array_equal(back.forward, case.forward)
    np.testing.assert_array_equal(back.valid, case.valid)
    with h5py.File(p) as f:
        assert f.attrs["format_version"] == FORMAT_VERSION and f.attrs["case_id"] == "affine-1"
        assert json.loads(f.attrs["stats"]) == {"dof": 3}
        assert f["truth/forward"].dtype == np.float32 and f["reference/labels"].dtype == np.uint8
    assert not list(tmp_path.glob("test/*.tmp"))
    assert p.stat().st_mode & 0o044 == 0o044  # readable by the service user, not 0600 from mkstemp


def test_bundle_rejects_wrong_shapes_and_versions(tmp_path):
    case = affine_case()
    case.forward = case.forward[:-1]
    with pytest.raises(BundleError, match="truth/forward"):
        write_bundle(tmp_path / "x.h5", case)
    p = write_bundle(tmp_path / "y.h5", affine_case())
    with h5py.File(p, "a") as f:
        f.attrs["format_version"] = 99
    with pytest.raises(BundleError, match="format_version 99"):
        BundleReader(p)
    with h5py.File(p, "a") as f:
        f.attrs["format_version"] = FORMAT_VERSION - 1      # an older bundle: refused, with the way out
    with pytest.raises(BundleError, match="rebuild it"):
        BundleReader(p)


def test_public_nifti_export_keeps_geometry(tmp_path):
    import SimpleITK as sitk
    case = affine_case()
    p = write_bundle(tmp_path / "c.h5", case)
    files = export_public_nifti(p, tmp_path / "public")
    img = sitk.ReadImage(str(files["reference.nii.gz"]))
    assert Grid.from_sitk(img).mismatch(case.grid) == []
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), case.reference_image)
    lab = sitk.ReadImage(str(files["reference_labels.nii.gz"]))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(lab), case.reference_labels)


@pytest.fixture
def truth(tmp_path):
    p = write_bundle(tmp_path / "c.h5", affine_case())
    with BundleReader(p) as r:
        return CaseTruth.from_bundle(r)


def test_exact_inverse_scores_near_zero(truth):
    s = score_field(truth, truth.inverse, "inverse")
    assert s["domain"]["eps_abs"]["max"] < 1e-4  # float32 storage
    assert s["prostate"]["dice"]["mean"] == pytest.approx(1.0)
    assert s["domain"]["fold_fraction"]["mean"] == 0.0
    assert s["domain"]["sdlogj"]["mean"] < 1e-6  # an affine map has a constant Jacobian


def test_overlap_is_not_correspondence(truth):
    # zero field: the organ is misplaced, so Dice drops, and ε equals |u|
    s0 = score_field(truth, np.zeros_like(truth.forward), "inverse")
    assert s0["prostate"]["dice"]["mean"] < 0.99
    # the forward field submitted as if it were the inverse: about twice the true displacement
    s1 = score_field(truth, truth.forward, "inverse")
    assert s1["domain"]["eps_abs"]["mean"] == pytest.approx(2 * s0["domain"]["eps_abs"]["mean"], rel=0.05)


def test_sdlogj_of_a_smooth_nonlinear_map(truth):
    x = truth.grid.voxel_centers()
    f = truth.inverse.astype(np.float64).copy()
    f[..., 2] += 0.2 * np.sin(x[..., 2] / 6.0)  # J varies between about 1 - 0.033 and 1 + 0.033 around the affine part
    s = score_field(truth, f, "inverse")
    assert 0.005 < s["domain"]["sdlogj"]["mean"] < 0.05
    assert s["domain"]["fold_fraction"]["mean"] == 0.0


def test_zero_field_scores_truth_magnitude(truth):
    s = score_field(truth, np.zeros_like(truth.forward), "inverse")
    um = norm(truth.forward.astype(np.float64))[truth.valid]
    assert s["domain"]["eps_abs"]["mean"] == pytest.approx(um.mean(), rel=1e-6)
    assert s["domain"]["eps_rel_robust"]["mean"] == pytest.approx(1.0, rel=1e-6)
    assert s["domain"]["eps_rel"]["mean"] == pytest.approx(1.0, rel=1e-6)


def test_translation_offset_gives_known_error(truth):
    d = np.array([0.3, -0.4, 1.2])  # |d| = 1.3
    s = score_field(truth, truth.inverse + d, "inverse")
    assert s["domain"]["eps_abs"]["mean"] == pytest.approx(1.3, abs=1e-4)
    assert s["domain"]["eps_abs"]["std"] < 1e-4


def test_forward_convention_with_exact_forward_scores_zero(truth):
    s = score_field(truth, truth.forward, "forward")
    assert s["domain"]["eps_abs"]["max"] < 1e-4


def test_fold_is_counted(truth):
    f = truth.inverse.astype(np.float64).copy()
    x = truth.grid.voxel_centers()
    f[..., 0] = -2.0 * x[..., 0]  # det J = -1 everywhere
    s = score_field(truth, f, "inverse")
    assert s["domain"]["fold_fraction"]["mean"] == 1.0


def test_self_score_summary(truth):
    ss = truth_self_score(truth)
    assert set(ss) >= {"domain", "prostate", "soft_tissue"}
    assert ss["prostate"]["max"] < 1e-4
