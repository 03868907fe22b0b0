"""The mechanical box beyond the image ROI (solver/mesh.py box_margin_mm) and the box sensitivity."""
import numpy as np
import pytest

from solver.anatomy import build_anatomy
from solver.mesh import build_mesh
from solver.scene import GridSpec, MeshSettings, Scene
from solver.uncertainty import box_sensitivity

GRID = GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))


@pytest.fixture(scope="module")
def tiny():
    sc = Scene(case_id="box", suite="t", grid=GRID, mesh=MeshSettings(coarse_voxels=4, levels=[2.0], box_margin_mm=0.0,
                                                                   box_grading=1.0))
    return sc, build_anatomy(sc)


def test_the_box_grows_in_whole_coarse_cells_and_the_padding_stays_coarse(tiny):
    sc, anat = tiny
    m0 = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 2.0, box_margin_mm=0.0)
    m1 = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 2.0, box_margin_mm=20.0)
    lo0, hi0 = (np.asarray(v) for v in m0.info["box_mm"])
    lo1, hi1 = (np.asarray(v) for v in m1.info["box_mm"])
    # 20 mm rounds up to two 16 mm coarse cells, on every side where tissue touches the box face
    grown = np.concatenate([lo0 - lo1, hi1 - hi0])
    assert set(np.round(grown, 6)) <= {0.0, 32.0} and (grown == 32.0).sum() >= 2
    assert m0.in_roi.all() and not m1.in_roi.all()
    pad = ~m1.in_roi
    vol = np.abs(np.linalg.det(m1.nodes[m1.tets[:, 1:]] - m1.nodes[m1.tets[:, :1]])) / 6.0
    h = np.cbrt(6.0 * vol)
    # the ROI part is refined to the level (8 mm), the padding keeps (mostly) its 16 mm cells
    assert np.median(h[pad]) == pytest.approx(16.0, rel=1e-6) and h[m1.in_roi].min() < 8.01
    assert pad.sum() > 0.2 * m1.n_tets


def test_box_sensitivity_decays_as_the_box_grows(tiny):
    sc, anat = tiny
    figs = []
    for margin in (0.0, 32.0):
        s = sc.model_copy(update={"mesh": sc.mesh.model_copy(update={"box_margin_mm": margin})})
        figs.append(box_sensitivity(s, anat, 2.0))
    near, far = (f["regions"] for f in figs)
    assert figs[1]["box_margin_mm"] == 32.0 and figs[1]["growth_mm"] == 32.0
    for r in ("domain", "prostate"):
        assert near[r]["mean"] > 0 and far[r]["mean"] < 0.6 * near[r]["mean"], r


def test_graded_padding_reaches_the_margin_exactly_with_growing_cells():
    from solver.mesh import padding_widths
    w = padding_widths(64.0, 4, 1.0)                 # uniform: whole coarse cells, rounded up
    assert np.allclose(w, 4.0) and w.size == 16
    g = padding_widths(100.0, 4, 1.5)
    assert g.sum() == pytest.approx(100.0) and np.allclose(g[1:-1] / g[:-2], 1.5) and g[0] == 4.0
    assert g.size < 100.0 / 4 / 2                    # far fewer cells than a uniform padding
    # a larger margin changes only the outermost cells
    h = padding_widths(132.0, 4, 1.5)
    assert h.sum() == pytest.approx(132.0) and np.allclose(h[: g.size - 1], g[:-1])
    assert padding_widths(0.0, 4, 1.5).size == 0


def test_a_graded_box_keeps_the_roi_mesh_and_grows_to_the_margin(tiny):
    sc, anat = tiny
    s = sc.mesh.model_copy(update={"box_grading": 1.5})
    m0 = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 2.0, box_margin_mm=0.0)
    m1 = build_mesh(anat.labels, anat.grid, sc.materials, s, 2.0, box_margin_mm=200.0)
    lo0, hi0 = (np.asarray(v) for v in m0.info["box_mm"])
    lo1, hi1 = (np.asarray(v) for v in m1.info["box_mm"])
    grown = np.concatenate([lo0 - lo1, hi1 - hi0])
    assert np.isclose(grown, 200.0).sum() >= 2 and np.all(np.isclose(grown, 200.0) | np.isclose(grown, 0.0))
    assert m1.in_roi.sum() == m0.in_roi.sum()        # the ROI part is meshed as before
    uniform = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 2.0, box_margin_mm=200.0)
    assert (~m1.in_roi).sum() < 0.3 * (~uniform.in_roi).sum()   # the far field stays cheap
