"""The error map of a figure is the scored ε: its region means are score_field's, for both conventions."""
import numpy as np
import pytest

from solver.figures import error_magnitude, error_panel
from solver.scoring import CaseTruth, score_field
from tests.factories import affine_case


def _truth():
    c = affine_case(A=np.diag([0.03, -0.02, 0.015]), t=np.array([2.0, -1.0, 1.5]))
    return CaseTruth(grid=c.grid, forward=c.forward, inverse=c.inverse, valid=c.valid,
                     reference_labels=c.reference_labels, deformed_labels=c.deformed_labels,
                     labels_table=c.labels_table)


@pytest.mark.parametrize("convention,scale", [("inverse", 0.5), ("inverse", 1.3), ("forward", 0.7)])
def test_error_map_means_are_the_scores(convention, scale):
    t = _truth()
    field = scale * (t.inverse if convention == "inverse" else t.forward).astype(np.float64)
    eps = error_magnitude(t.forward, t.inverse, t.grid, field, convention)
    scores = score_field(t, field, convention)
    # the map is the numpy composition; the scores come from the compiled kernels, which agree with it to
    # 1e-6 mm (tests/solver/test_kernels.py): the same tolerance here
    for region, mask in t.regions("reference").items():
        assert eps[mask].mean() == pytest.approx(scores[region]["eps_abs"]["mean"], rel=1e-9, abs=1e-6)
        assert eps[mask].max() == pytest.approx(scores[region]["eps_abs"]["max"], rel=1e-9, abs=1e-6)


def test_zero_field_error_is_the_true_motion_and_unscored_voxels_are_blank():
    t = _truth()
    eps = error_magnitude(t.forward, t.inverse, t.grid, np.zeros_like(t.inverse, np.float64))
    np.testing.assert_allclose(eps, np.linalg.norm(t.forward.astype(np.float64), axis=-1), rtol=1e-12)
    p = error_panel(eps, t.valid, t.reference_labels, "zero")
    assert np.isnan(p.volume[~t.valid]).all() and np.isfinite(p.volume[t.valid]).all()
    assert p.vmin == 0.0 and p.vmax == pytest.approx(np.percentile(eps[t.valid], 99))
    with pytest.raises(ValueError):
        error_magnitude(t.forward, t.inverse, t.grid, eps[..., None].repeat(3, -1), "backward")
