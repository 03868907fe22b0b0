"""The periprostatic and moving regions are what they claim, on analytic labels and fields."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from solver.grid import Grid
from solver.scoring import (MOVING_MM, PERIPROSTATIC_MM, REGIONS, CaseTruth, periprostatic_mask, region_masks,
                            score_field)
from tests.factories import affine_case

TABLE = {0: "outside", 1: "soft_tissue", 3: "prostate"}


def _rot(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.mark.parametrize("direction", [np.eye(3), _rot(30.0) @ np.diag([1, -1, -1])])
def test_periprostatic_is_within_10mm_of_the_prostate_by_brute_force(direction):
    grid = Grid(size=(30, 26, 22), spacing=(1.5, 2.0, 2.5), origin=(-20.0, -25.0, 10.0),
                direction=tuple(direction.ravel()))
    x = grid.voxel_centers()
    c = x[11, 13, 15]
    labels = np.ones(grid.shape, np.uint8)
    labels[np.linalg.norm((x - c) / [7.0, 5.0, 6.0], axis=-1) <= 1.0] = 3   # an ellipsoid prostate
    valid = np.ones(grid.shape, bool)
    valid[:, :, :4] = False
    m = region_masks(labels, TABLE, valid, grid=grid)["periprostatic"]
    d, _ = cKDTree(x[labels == 3]).query(x.reshape(-1, 3))
    d = d.reshape(grid.shape)
    outside = (labels != 3) & valid
    # exact up to round-off of the rotated coordinates at ties (d = 10 mm is 4 x 2.5 mm, 5 x 2 mm, ...)
    assert not (m & ~(outside & (d <= PERIPROSTATIC_MM + 1e-9))).any()
    assert not ((outside & (d <= PERIPROSTATIC_MM - 1e-9)) & ~m).any()
    assert m.sum() > 100 and not (m & (labels == 3)).any() and not (m & ~valid).any()
    # a thinner reach is a subset; no prostate, no region
    assert not (periprostatic_mask(labels, 3, grid, 5.0) & ~periprostatic_mask(labels, 3, grid)).any()
    assert "periprostatic" not in region_masks(np.ones(grid.shape, np.uint8), TABLE, valid, grid=grid)


def test_moving_is_true_motion_above_1mm():
    grid = Grid(size=(20, 18, 16), spacing=(2.0, 2.0, 2.5), origin=(-20.0, -18.0, -20.0))
    x = grid.voxel_centers()
    u = np.zeros(grid.shape + (3,))
    u[..., 2] = 0.1 * x[..., 2]                      # |u| = |z| / 10: moving iff |z| > 10 mm
    valid = np.ones(grid.shape, bool)
    valid[0] = False
    m = region_masks(np.ones(grid.shape, np.uint8), TABLE, valid, displacement=u)["moving"]
    assert np.array_equal(m, (np.abs(x[..., 2]) > 10.0 * MOVING_MM) & valid)
    assert 0 < m.sum() < valid.sum()


def test_scores_cover_the_new_regions_and_identity_scores_the_true_motion():
    case = affine_case(t=np.array([1.2, -0.5, 0.8]))
    truth = CaseTruth(grid=case.grid, forward=case.forward, inverse=case.inverse, valid=case.valid,
                      reference_labels=case.reference_labels, deformed_labels=case.deformed_labels,
                      labels_table=case.labels_table)
    zero = score_field(truth, np.zeros(case.grid.shape + (3,)), "inverse")
    assert {"domain", "prostate", "periprostatic", "moving"} <= set(zero) and set(REGIONS) <= set(zero)
    umag = np.linalg.norm(case.forward.astype(np.float64), axis=-1)
    for region, mask in truth.regions("reference").items():
        # the zero field's error is the true motion itself, voxel by voxel
        assert zero[region]["eps_abs"]["mean"] == pytest.approx(umag[mask].mean(), rel=1e-6)
        assert zero[region]["n_voxels"]["mean"] == mask.sum()
    assert zero["moving"]["truth_disp"]["mean"] > MOVING_MM
    perfect = score_field(truth, case.inverse, "inverse")
    assert perfect["moving"]["eps_abs"]["mean"] < 1e-3 and perfect["periprostatic"]["fold_fraction"]["mean"] == 0.0
    # deformed-side regions come from the deformed labels and |w|
    dm = truth.regions("deformed")
    assert np.array_equal(dm["moving"], (np.linalg.norm(case.inverse.astype(np.float64), axis=-1) > MOVING_MM)
                          & truth.deformed_valid())
