"""The drawn load parameters do what they claim (solver.loads.parametric_displacement)."""
import numpy as np
import pytest
from scipy import ndimage

from solver import labels as L
from solver.anatomy import build_anatomy
from solver.load_draws import draw_pressure_load, draw_surface_load
from solver.loads import parametric_displacement, tilt_matrix
from solver.scene import GridSpec, RectalSegment, Scene, SurfaceLoad

BLADDER_ONLY = dict(rectum_distension_mm=0.0, bladder_change_mm=3.0, bladder_base_descent_mm=2.0)


@pytest.fixture(scope="module")
def anat():
    return build_anatomy(Scene(case_id="t", grid=GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))))


def _deep_bladder(anat, depth_vox=2):
    bl = np.isin(anat.labels, (L.BLADDER, L.BLADDER_LUMEN))
    return ndimage.binary_erosion(bl, iterations=depth_vox), anat.grid.voxel_centers()


def _base(anat):
    pb = anat.grid.voxel_centers()[np.isin(anat.labels, (L.BLADDER, L.BLADDER_LUMEN))]
    return np.array([pb[:, 0].mean(), pb[:, 1].mean(), pb[:, 2].min()])


def test_asymmetry_scales_left_and_right_growth(anat):
    deep, xyz = _deep_bladder(anat)
    a = _base(anat)
    p = xyz[deep]
    q = p.copy()
    q[:, 0] = 2 * a[0] - p[:, 0]                     # mirror image about the base point
    keep = (p[:, 0] - a[0] > 4.0) & deep[tuple(np.rint(anat.grid.physical_to_index(q)[:, ::-1]).astype(int).T)]
    p, q = p[keep], q[keep]
    assert len(p) > 20
    vp = parametric_displacement(p, anat.labels, anat.grid, SurfaceLoad(**BLADDER_ONLY, bladder_lateral_asymmetry=0.5))
    vq = parametric_displacement(q, anat.labels, anat.grid, SurfaceLoad(**BLADDER_ONLY, bladder_lateral_asymmetry=0.5))
    np.testing.assert_allclose(vp[:, 0] / -vq[:, 0], 1.5 / 0.5, rtol=1e-9)
    np.testing.assert_allclose(vp[:, 1:], vq[:, 1:], atol=1e-12)


def test_shift_translates_the_bladder_and_tilt_rotates_its_growth(anat):
    deep, xyz = _deep_bladder(anat)
    p = xyz[deep]
    base = SurfaceLoad(**BLADDER_ONLY)
    v0 = parametric_displacement(p, anat.labels, anat.grid, base)
    vs = parametric_displacement(p, anat.labels, anat.grid, base.model_copy(update={"bladder_shift_mm": (1.0, -2.0, 0.5)}))
    np.testing.assert_allclose(vs - v0, np.broadcast_to([1.0, -2.0, 0.5], v0.shape), atol=1e-12)
    # tilted growth at p equals R times the untilted growth at a + R^T (p - a), inside the bladder
    a = _base(anat)
    R = tilt_matrix((20.0, -10.0))
    q = a + (p - a) @ R
    inside = deep[tuple(np.clip(np.rint(anat.grid.physical_to_index(q)[:, ::-1]).astype(int), 0,
                                np.array(anat.grid.shape) - 1).T)]
    assert inside.sum() > 20
    vt = parametric_displacement(p[inside], anat.labels, anat.grid, base.model_copy(update={"bladder_tilt_deg": (20.0, -10.0)}))
    vu = parametric_displacement(q[inside], anat.labels, anat.grid, base)
    np.testing.assert_allclose(vt, vu @ R.T, atol=1e-9)


def test_one_segment_over_the_prostate_is_the_default_distension(anat):
    zp = anat.grid.voxel_centers()[..., 2][anat.labels == L.PROSTATE]
    pts = anat.grid.voxel_centers()[np.isin(anat.labels, (L.RECTUM, L.RECTUM_LUMEN))]
    plain = SurfaceLoad(bladder_change_mm=0.0, bladder_base_descent_mm=0.0, rectum_distension_mm=3.0)
    seg = plain.model_copy(update={"rectum_segments": [
        RectalSegment(center_mm=0.0, length_mm=float(zp.max() - zp.min()), distension_mm=3.0)]})
    np.testing.assert_allclose(parametric_displacement(pts, anat.labels, anat.grid, seg),
                               parametric_displacement(pts, anat.labels, anat.grid, plain), atol=1e-12)
    # a narrowing segment moves the anterior wall posteriorly (+y) where a distension moves it anteriorly
    neg = plain.model_copy(update={"rectum_segments": [RectalSegment(center_mm=0.0, length_mm=40.0, distension_mm=-2.0)]})
    vy_pos = parametric_displacement(pts, anat.labels, anat.grid, plain)[:, 1]
    vy_neg = parametric_displacement(pts, anat.labels, anat.grid, neg)[:, 1]
    assert vy_pos.min() < -1.0 and vy_neg.max() > 0.5


def test_draws_are_seeded_and_varied():
    rng = lambda k: np.random.default_rng(k)  # noqa: E731
    assert draw_surface_load(rng(1))[0] == draw_surface_load(rng(1))[0]
    loads = [draw_surface_load(rng(k), magnitude=2.0) for k in range(40)]
    tags = [t for _, t in loads]
    assert {t["bladder"] for t in tags} == {"filling", "voiding"} and {t["rectal_content"] for t in tags} == {"gas", "stool"}
    assert all(l.scale == 2.0 for l, _ in loads)
    for l, t in loads:
        signs = [np.sign(s.distension_mm) for s in l.rectum_segments]
        assert signs == ([1.0, -1.0] if t["rectal_content"] == "gas" else [1.0])
        assert np.sign(l.bladder_change_mm) == (1.0 if t["bladder"] == "filling" else -1.0)
    p = [draw_pressure_load(rng(k))[0] for k in range(20)]
    assert all(x.bladder_pressure_kPa < 0 and np.linalg.norm(x.gradient_per_mm) > 0 for x in p)
    assert len({x.bladder_pressure_kPa for x in p}) == 20


def test_pressure_gradient_total_force_is_p_volume_g(anat):
    """Closed lumen surface: sum_f p (1 + g.(c_f - c0)) (-n_f a_f) = p V g exactly (divergence theorem)."""
    from solver.fem import face_area_normals
    from solver.loads import boundary_conditions
    from solver.mesh import build_mesh
    from solver.scene import MeshSettings, PressureLoad, default_materials

    mesh = build_mesh(anat.labels, anat.grid, default_materials(), MeshSettings(coarse_voxels=4), 1.0)
    faces = mesh.faces["bladder_lumen"]
    an = face_area_normals(mesh.nodes, faces)            # area-weighted normals, out of the solid
    c = mesh.nodes[faces].mean(axis=1)
    V = -float((c * an).sum()) / 3.0                     # the lumen's volume (normals point into it)
    assert V > 1e4
    g = np.array([0.01, -0.02, 0.015])
    p0 = -0.4
    uniform = boundary_conditions(mesh, anat.labels, anat.grid, PressureLoad(bladder_pressure_kPa=p0)).force
    graded = boundary_conditions(mesh, anat.labels, anat.grid,
                                 PressureLoad(bladder_pressure_kPa=p0, gradient_per_mm=tuple(g))).force
    np.testing.assert_allclose(uniform.reshape(-1, 3).sum(axis=0), 0.0, atol=1e-9 * np.abs(uniform).sum())
    np.testing.assert_allclose(graded.reshape(-1, 3).sum(axis=0), p0 * V * g, rtol=1e-9)


def test_day2_draws_when_the_generator_has_them():
    from solver.load_draws import draw_day2_load, match_available
    from solver.suites import split_scenes

    if not match_available():
        pytest.skip("this build has no day-2 match load (scene.MatchLoad)")
    from solver.scene import Filling
    loads = [draw_day2_load(np.random.default_rng(k))[0] for k in range(20)]
    day1 = Filling().bladder_volume_ml
    assert all(20.0 <= abs(l.day2.bladder_volume_ml - day1) <= 80.0 for l in loads)
    assert len({l.day2.content_seed for l in loads}) == 20
    # the day-2 shape is drawn too, within its stated bounds (solver.load_draws)
    from solver.load_draws import DAY2_ASPECT, DAY2_LEAN_MM, DAY2_RECTUM_LATERAL_MM
    lean = np.array([l.day2.bladder_lean_mm for l in loads])
    aspect = np.array([l.day2.bladder_aspect for l in loads])
    assert (np.abs(lean) <= DAY2_LEAN_MM).all() and (lean[:, 1] <= 0.4 * DAY2_LEAN_MM[1]).all()
    assert np.ptp(lean[:, 0]) > DAY2_LEAN_MM[0] and np.ptp(lean[:, 1]) > 0.5 * DAY2_LEAN_MM[1]
    assert ((aspect >= DAY2_ASPECT[0]) & (aspect <= DAY2_ASPECT[1])).all() and aspect.std(axis=0).min() > 0.05
    lat = np.array([l.day2.rectum_lateral_mm for l in loads])
    assert (np.abs(lat) <= DAY2_RECTUM_LATERAL_MM).all() and (lat > 0).any() and (lat < 0).any()
    pockets = [l.day2.rectum_pocket_mm for l in loads]
    assert 0 < sum(p != 0.0 for p in pockets) < 20
    exp1 = [s for s in split_scenes("pelvis-quick", "train") if s.tags["case"] == "exp1"]
    assert all(s.load.kind == "match" for s in exp1)
