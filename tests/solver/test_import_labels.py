"""``physreg build`` on an imported NIfTI label volume without a CT: the image is synthesised on it.

The label volume is written here with its own ids, a reversed x axis and anisotropic spacing.
"""
import json

import numpy as np
import pytest
import SimpleITK as sitk
import yaml

from solver import labels as L
from solver.anatomy import build_anatomy, synthetic_pelvis
from solver.grid import Grid
from solver.scene import GridSpec, Scene, ShapeParams

SPACING = (4.0, 5.0, 6.0)
SIZE = (48, 29, 30)
FILE_IDS = {lid: 100 + 3 * lid for lid in L.PELVIS_LABELS if lid != L.OUTSIDE}   # the file's own ids


def _flipped_grid() -> Grid:
    """x reversed (direction -1), anisotropic; the box covers the default ROI."""
    half = (np.asarray(SIZE) - 1) * np.asarray(SPACING) / 2
    c = np.array([0.0, 6.0, 28.0])
    origin = (c[0] + half[0], c[1] - half[1], c[2] - half[2])   # x runs from +x to -x
    return Grid(size=SIZE, spacing=SPACING, origin=origin, direction=(-1, 0, 0, 0, 1, 0, 0, 0, 1))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    d = tmp_path_factory.mktemp("imp")
    grid = _flipped_grid()
    truth = synthetic_pelvis(grid, 3, ShapeParams())
    raw = np.zeros(truth.labels.shape, np.uint16)
    for lid, fid in FILE_IDS.items():
        raw[truth.labels == lid] = fid
    sitk.WriteImage(grid.to_sitk(raw), str(d / "seg.nii.gz"))
    names = {fid: f"seg_{L.PELVIS_LABELS[lid]}" for lid, fid in FILE_IDS.items()}
    roles = {L.PELVIS_LABELS[lid]: [f"seg_{L.PELVIS_LABELS[lid]}"] for lid in FILE_IDS}
    scene = {"case_id": "imported-flip", "suite": "import-test", "grid": {"size": [16, 16, 16]},
             "anatomy": {"kind": "imported", "labels_path": "seg.nii.gz", "label_names": names, "roles": roles},
             "mesh": {"coarse_voxels": 4, "levels": [1.0], "select_level": False}}
    (d / "scene.yaml").write_text(yaml.safe_dump(scene))
    return d, grid, truth


def test_labels_read_back_on_their_own_grid(written):
    d, grid, truth = written
    sc = Scene.from_file(d / "scene.yaml")
    assert sc.anatomy.image_path is None
    a = build_anatomy(sc)
    assert not a.grid.mismatch(grid)                     # reversed axis and spacing kept, not the scene grid
    assert a.grid.direction_matrix[0, 0] == -1 and tuple(a.grid.spacing) == SPACING
    assert np.array_equal(a.labels, truth.labels)
    # the same physical anatomy as on an ordinary grid: prostate centroid within a voxel
    plain = synthetic_pelvis(GridSpec(size=(48, 36, 44), spacing=(4.0,) * 3).to_grid(), 3, ShapeParams())
    c = lambda v: v.grid.voxel_centers()[v.labels == L.PROSTATE].mean(axis=0)  # noqa: E731
    assert np.linalg.norm(c(a) - c(plain)) < 4.0


def test_image_is_synthesised_from_the_labels(written):
    d, _, truth = written
    a = build_anatomy(Scene.from_file(d / "scene.yaml"))
    assert a.params["image"] == "synthesised"
    med = lambda lid: float(np.median(a.image[a.labels == lid]))  # noqa: E731
    assert med(L.FAT) < -50 and 20 < med(L.PROSTATE) < 60 and med(L.BONE) > 200
    assert med(L.BLADDER_LUMEN) < med(L.PROSTATE) - 15             # urine darker than the gland
    assert a.image[a.labels == L.SOFT_TISSUE].std() > 3


def test_build_command_writes_a_case_from_the_label_volume(written, tmp_path, capsys):
    import argparse

    from solver.bundle import read_bundle
    from solver.pipeline import build_command
    d, grid, truth = written
    rc = build_command(argparse.Namespace(scene=str(d / "scene.yaml"), out=str(tmp_path), json=True))
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    b = read_bundle(out["path"])
    assert not b.grid.mismatch(grid)
    assert np.array_equal(b.reference_labels, truth.labels)
    assert b.stats["min_det_jacobian"] > 0 and b.stats["prostate_mean_displacement_mm"] > 0.1
