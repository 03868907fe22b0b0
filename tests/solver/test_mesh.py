"""Graded multi-material Kuhn mesh and its boundary conditions."""
import numpy as np
import pytest

from solver import labels as L
from solver.anatomy import build_anatomy
from solver.loads import boundary_conditions, dense_surface_points
from solver.mesh import build_mesh, refine_box
from solver.p1 import signed_volumes
from solver.scene import GridSpec, MeshSettings, Scene, SurfaceLoad

GRID = GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))


@pytest.fixture(scope="module")
def case():
    sc = Scene(case_id="t", grid=GRID, mesh=MeshSettings(coarse_voxels=4, levels=[1.0]))
    anat = build_anatomy(sc)
    return sc, anat, build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)


def _dihedral_min(p, t):
    P = p[t]
    ang = []
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]
    n = [np.cross(P[:, f[1]] - P[:, f[0]], P[:, f[2]] - P[:, f[0]]) for f in faces]
    n = [v / np.linalg.norm(v, axis=1, keepdims=True) for v in n]
    for a in range(4):
        for b in range(a + 1, 4):
            ang.append(180.0 - np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n[a], n[b]), -1, 1))))
    return float(np.min(ang))


def test_box_mesh_is_conforming_graded_and_well_shaped(case):
    sc, anat, _ = case
    p, t, rounds = refine_box(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)
    assert rounds >= 3
    assert (np.abs(signed_volumes(p, t)) > 1e-9).all()
    # conforming: every face is shared by two tets except on the box planes
    f = np.sort(t[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3), axis=1)
    _, cnt = np.unique(f, axis=0, return_counts=True)
    assert cnt.max() == 2
    uf, cnt = np.unique(f, axis=0, return_counts=True)
    once = uf[cnt == 1]
    lo, hi = p.min(axis=0), p.max(axis=0)
    on_plane = np.zeros(len(once), bool)
    for ax in range(3):
        c = p[once][:, :, ax]
        on_plane |= np.all(np.isclose(c, lo[ax]), axis=1) | np.all(np.isclose(c, hi[ax]), axis=1)
    assert on_plane.all()
    h = np.cbrt(6 * np.abs(signed_volumes(p, t)))
    assert h.max() >= 4 * h.min() - 1e-9                    # graded
    cen = p[t].mean(axis=1)
    roi = np.all((cen > -0.5) & (cen < np.asarray(anat.grid.size) - 0.5), axis=1)
    # fewer than a uniform fine mesh (bone interfaces too are at one voxel at this level, solver/mesh.py)
    assert roi.sum() < 0.9 * 6 * np.prod(anat.grid.size)
    assert _dihedral_min(p, t[roi]) > 40.0                  # Kuhn classes: 45 degrees
    # the graded far field (cells growing 1.5x outward) is elongated, never degenerate
    assert _dihedral_min(p, t[~roi]) > 5.0


def test_mesh_materials_and_sets(case):
    sc, anat, m = case
    assert (signed_volumes(m.nodes, m.tets) > 0).all()
    assert not np.isin(m.material, (L.BONE, L.BLADDER_LUMEN, L.RECTUM_LUMEN, L.OUTSIDE)).any()
    assert set(np.unique(m.material)) >= {L.PROSTATE, L.BLADDER, L.RECTUM, L.SOFT_TISSUE}
    # fine tets lie inside one voxel, so their material is that voxel's label (staircase exact)
    idx = anat.grid.physical_to_index(m.nodes)
    pt = idx[m.tets]
    c = np.rint(pt.mean(axis=1))
    inside_one = np.all(np.abs(pt - c[:, None, :]) <= 0.5 + 1e-9, axis=(1, 2)) & m.in_roi  # not the box padding
    assert inside_one[m.in_roi].mean() > 0.5
    ci = c[inside_one].astype(int)
    assert np.array_equal(m.material[inside_one], anat.labels[ci[:, 2], ci[:, 1], ci[:, 0]])
    # node sets
    for organ, wall in (("bladder", L.BLADDER), ("rectum", L.RECTUM)):
        on_wall = np.unique(m.tets[m.material == wall])
        assert np.isin(m.sets[f"{organ}_outer"], on_wall).all() and m.sets[f"{organ}_outer"].size > 50
        assert np.isin(m.sets[f"{organ}_lumen_side"], on_wall).all() and m.sets[f"{organ}_lumen_side"].size > 50
    lo, hi = idx.min(axis=0), idx.max(axis=0)
    b = idx[m.sets["roi_boundary"]]
    assert np.all(np.any(np.isclose(b, lo) | np.isclose(b, hi), axis=1))
    assert m.sets["bone"].size > 50


@pytest.mark.parametrize("organ,lumen", [("bladder", L.BLADDER_LUMEN), ("rectum", L.RECTUM_LUMEN)])
def test_lumen_faces_point_into_the_lumen(case, organ, lumen):
    _, anat, m = case
    f = m.faces[f"{organ}_lumen"]
    assert len(f) > 50
    p = m.nodes[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    probe = p.mean(axis=1) + 0.25 * min(anat.grid.spacing) * n
    idx = np.rint(anat.grid.physical_to_index(probe)).astype(int)
    assert (anat.labels[idx[:, 2], idx[:, 1], idx[:, 0]] == lumen).mean() > 0.99


def test_finer_level_has_more_nodes(case):
    sc, anat, m = case
    m2 = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 2.0)
    assert m2.n_nodes < m.n_nodes


def _assert_prostate_free(m, bc):
    prost_only = np.setdiff1d(np.unique(m.tets[m.material == L.PROSTATE]),
                              np.unique(m.tets[m.material != L.PROSTATE]))
    assert prost_only.size > 0
    assert not np.isin(bc.fixed_nodes, prost_only).any()
    # stronger: no constrained node touches a prostate tet at all
    assert not np.isin(bc.fixed_nodes, m.sets["prostate"]).any()


def test_surface_loads_never_constrain_the_prostate(case):
    sc, anat, m = case
    bc = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad())
    _assert_prostate_free(m, bc)
    # organ surfaces prescribed, bones and ROI boundary fixed at zero
    vals = dict(zip(bc.fixed_nodes.tolist(), map(tuple, bc.fixed_values)))
    zero = np.union1d(m.sets["bone"], m.sets["roi_boundary"])
    assert all(vals[i] == (0.0, 0.0, 0.0) for i in zero.tolist())
    moved = np.linalg.norm(bc.fixed_values, axis=1)
    ld = SurfaceLoad()
    assert 0 < moved.max() <= 2.0 * (ld.bladder_change_mm + ld.bladder_base_descent_mm + ld.rectum_distension_mm)
    # scale multiplies the load
    bc2 = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad(scale=2.0))
    assert np.allclose(bc2.fixed_values, 2.0 * bc.fixed_values)
    # target-driven data: a label map shifted by one voxel, and target surfaces
    shifted = anat.labels.copy()
    shifted[1:] = anat.labels[:-1]  # one voxel superior, no wrap-around
    bct = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad(), target_labels=shifted)
    _assert_prostate_free(m, bct)
    organ_nodes = np.setdiff1d(bct.fixed_nodes, zero)
    d = bct.fixed_values[np.isin(bct.fixed_nodes, organ_nodes)]
    assert np.linalg.norm(d, axis=1).max() <= anat.grid.spacing[2] + 2.0     # no stray projections
    assert d[:, 2].mean() > 0.3 and np.abs(d[:, :2].mean(axis=0)).max() < 0.15  # the shift is superior
    surf = {f"{o}_outer": dense_surface_points(np.isin(shifted, (w, lu)), anat.grid)
            for o, w, lu in (("bladder", L.BLADDER, L.BLADDER_LUMEN), ("rectum", L.RECTUM, L.RECTUM_LUMEN))}
    bcs = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad(), target_surfaces=surf)
    _assert_prostate_free(m, bcs)


def test_prescribed_folds_release_exactly_the_wall_nodes_that_cause_them():
    """Two stacked unit cubes, the bottom plane fixed: the middle plane pushed 1.5 below the bottom folds the
    lower layer by the data alone, so its nodes are released; the top plane, moved rigidly with it, is kept."""
    from skfem import MeshTet

    from solver.hyperelastic import prescribed_folds
    from solver.loads import release_prescribed_folds

    m = MeshTet.init_tensor(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0, 2.0]))
    nodes, tets = m.p.T, m.t.T
    z = nodes[:, 2]
    zero, mid, top = np.flatnonzero(z == 0), np.flatnonzero(z == 1), np.flatnonzero(z == 2)
    sn = np.concatenate([mid, top])
    sv = np.tile([0.0, 0.0, -1.5], (sn.size, 1))
    kept, vals, released = release_prescribed_folds(nodes, tets, zero, sn, sv)
    assert released.tolist() == sorted(mid.tolist()) and kept.tolist() == top.tolist()
    assert np.array_equal(vals, sv[np.isin(sn, top)])
    fixed = np.concatenate([zero, kept])
    u = np.concatenate([np.zeros((zero.size, 3)), vals])
    assert prescribed_folds(nodes, tets, (3 * fixed[:, None] + np.arange(3)).ravel(), u.ravel()).size == 0
    same = release_prescribed_folds(nodes, tets, zero, sn, -0.1 * sv)  # data that fold nothing: unchanged
    assert np.array_equal(same[0], sn) and np.array_equal(same[1], -0.1 * sv) and same[2].size == 0


def test_surface_data_that_fold_walls_release_only_those_nodes(case):
    """x8 of the parametric load presses walls onto fixed neighbours: the data alone would fold elements of
    prescribed nodes only. Those organ nodes are released; every other node keeps 8 x its x1 value."""
    from solver.hyperelastic import prescribed_folds

    sc, anat, m = case
    bc1 = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad())
    bc8 = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad(scale=8.0))
    assert bc1.info["released_nodes"] == 0 and bc8.info["released_nodes"] > 0
    d1, v1 = bc1.fixed_dofs()
    assert prescribed_folds(m.nodes, m.tets, d1, 8.0 * v1).size > 0  # unreleased, x8 folds by the data alone
    assert prescribed_folds(m.nodes, m.tets, *bc8.fixed_dofs()).size == 0
    assert np.isin(bc8.fixed_nodes, bc1.fixed_nodes).all()
    assert bc1.fixed_nodes.size - bc8.fixed_nodes.size == bc8.info["released_nodes"]
    zero = np.union1d(m.sets["bone"], m.sets["roi_boundary"])
    assert np.isin(zero, bc8.fixed_nodes).all()  # only organ-surface nodes are released
    assert np.array_equal(bc8.fixed_values, 8.0 * bc1.fixed_values[np.isin(bc1.fixed_nodes, bc8.fixed_nodes)])


def test_parametric_surface_data_is_smooth(case):
    """The prescribed organ motion has a small gradient along every prescribed mesh edge.

    Both sides of a wall and neighbouring organs get one smooth field, so no edge between two
    prescribed nodes carries a jump: the volume p99 strain of experiment 1 follows from it.
    (The former voxel-normal offsets, tapered over 12 mm, gave p99 0.23 and max 0.42 here.)
    """
    sc, anat, m = case
    bc = boundary_conditions(m, anat.labels, anat.grid, SurfaceLoad())
    zero = np.union1d(m.sets["bone"], m.sets["roi_boundary"])
    val = np.zeros((m.n_nodes, 3))
    val[bc.fixed_nodes] = bc.fixed_values
    pres = np.zeros(m.n_nodes, bool)
    pres[bc.fixed_nodes] = True
    pres[zero] = False
    e = np.unique(np.sort(m.tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), axis=1), axis=0)
    e = e[pres[e].all(axis=1)]
    assert e.shape[0] > 1000
    g = np.linalg.norm(val[e[:, 0]] - val[e[:, 1]], axis=1) / np.linalg.norm(m.nodes[e[:, 0]] - m.nodes[e[:, 1]], axis=1)
    assert np.percentile(g, 99) <= 0.18
    # the rectal distension moves the anterior wall anteriorly (-y), the posterior wall barely
    rect = np.setdiff1d(np.union1d(m.sets["rectum_outer"], m.sets["rectum_lumen_side"]), zero)
    prost = anat.labels == L.PROSTATE
    z = anat.grid.voxel_centers()[..., 2][prost]
    at = rect[(m.nodes[rect, 2] > z.min()) & (m.nodes[rect, 2] < z.max())]
    y = m.nodes[at, 1]
    front, back = at[y < np.percentile(y, 15)], at[y > np.percentile(y, 85)]
    assert val[front, 1].mean() < -0.5 * SurfaceLoad().rectum_distension_mm
    assert abs(val[back, 1].mean()) < 0.25 * SurfaceLoad().rectum_distension_mm


def test_subvoxel_level_refines_only_near_the_prostate(case):
    from scipy import ndimage
    sc, anat, _ = case
    p1, t1, _ = refine_box(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)
    p2, t2, _ = refine_box(anat.labels, anat.grid, sc.materials, sc.mesh, 0.5)
    h2 = np.cbrt(6.0 * np.abs(signed_volumes(p2, t2)))
    small = h2 < 0.9
    assert small.any() and t2.shape[0] > t1.shape[0]
    # every sub-voxel tet lies within the sub-voxel margin (plus its reach and the bisection closure) of the prostate
    sp = min(anat.grid.spacing)
    d_pr = ndimage.distance_transform_edt(anat.labels != L.PROSTATE) * sp      # isotropic grid here
    cen = np.rint(p2[t2[small]].mean(axis=1)).astype(int)
    for a, n in enumerate(anat.labels.shape[::-1]):
        np.clip(cen[:, a], 0, n - 1, out=cen[:, a])
    d = d_pr[cen[:, 2], cen[:, 1], cen[:, 0]]
    assert d.max() <= sc.mesh.subvoxel_margin_mm + 3 * sp
    allc = np.clip(np.rint(p2[t2].mean(axis=1)).astype(int), 0, np.array(anat.labels.shape[::-1]) - 1)
    in_prostate = anat.labels[allc[:, 2], allc[:, 1], allc[:, 0]] == L.PROSTATE
    assert in_prostate.any() and (h2[in_prostate] < 0.9).all()                # the prostate itself is refined
    # away from the prostate the sub-voxel level is the one-voxel mesh: same tets
    far1 = {tuple(np.round(x, 6)) for x, c in zip(np.sort(p1[t1].reshape(-1, 12), axis=1), p1[t1].mean(axis=1))
            if _dist_at(d_pr, c) > sc.mesh.prostate_margin_mm + 4 * sp}
    far2 = {tuple(np.round(x, 6)) for x, c in zip(np.sort(p2[t2].reshape(-1, 12), axis=1), p2[t2].mean(axis=1))
            if _dist_at(d_pr, c) > sc.mesh.prostate_margin_mm + 4 * sp}
    assert far1 and far1 == far2
    # subvoxel_margin_mm=None: a sub-voxel level refines every interface like any other level
    glob = sc.mesh.model_copy(update={"subvoxel_margin_mm": None})
    p3, t3, _ = refine_box(anat.labels, anat.grid, sc.materials, glob, 0.5)
    small3 = np.cbrt(6.0 * np.abs(signed_volumes(p3, t3))) < 0.9
    c3 = np.clip(np.rint(p3[t3[small3]].mean(axis=1)).astype(int), 0, np.array(anat.labels.shape[::-1]) - 1)
    assert d_pr[c3[:, 2], c3[:, 1], c3[:, 0]].max() > sc.mesh.subvoxel_margin_mm + 3 * sp


def _dist_at(d, c):
    i = np.clip(np.rint(c).astype(int), 0, np.array(d.shape[::-1]) - 1)
    return d[i[2], i[1], i[0]]


def test_parametric_load_is_the_same_on_a_z_flipped_grid(case):
    """The same anatomy stored with a reversed z axis (direction z = -1) gets the same surface motion."""
    from solver.grid import Grid
    from solver.loads import parametric_displacement

    sc, anat, _ = case
    g = anat.grid
    top = g.index_to_physical([0.0, 0.0, g.size[2] - 1.0])
    d = np.array(g.direction, float).reshape(3, 3).copy()
    d[:, 2] *= -1.0
    flipped = Grid(size=g.size, spacing=g.spacing, origin=tuple(top), direction=tuple(d.ravel()))
    labels_f = anat.labels[::-1].copy()
    np.testing.assert_allclose(flipped.voxel_centers()[::-1], g.voxel_centers(), atol=1e-9)
    pts = g.voxel_centers()[np.isin(anat.labels, (L.BLADDER, L.RECTUM))]
    a = parametric_displacement(pts, anat.labels, g, sc.load)
    b = parametric_displacement(pts, labels_f, flipped, sc.load)
    assert np.abs(a).max() > 0.5
    np.testing.assert_allclose(b, a, atol=1e-6)


def test_face_partners_packed_keys_match_the_row_unique_path(case):
    """The packed-key pairing of faces (a 1M-tet mesh's hot spot) gives exactly the pairs np.unique over
    rows gives (the path for meshes of 2**21 nodes or more), and every pair is one face seen from both sides."""
    import solver.mesh as M

    sc, anat, _ = case
    _, t, _ = refine_box(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)
    fl, owner, partner = M._face_partners(t)
    a, b = M._pairs_packed(fl)
    ra, rb = M._pairs_rows(fl)
    def pairs(x, y):  # rows (smaller, larger), in row order
        p = np.sort(np.stack([x, y], 1), axis=1)
        return p[np.lexsort((p[:, 1], p[:, 0]))]
    np.testing.assert_array_equal(pairs(a, b), pairs(ra, rb))
    assert a.size > 0 and np.array_equal(np.sort(fl[a], axis=1), np.sort(fl[b], axis=1))
    inner = partner >= 0
    assert inner.sum() == 2 * a.size and (partner != owner).all()
    # every face is in one tet or two (conforming), and the tet across a face has its three nodes
    assert np.unique(np.concatenate([a, b])).size == 2 * a.size
    across = t[partner[inner]]
    for j in range(3):
        assert (across == fl[inner][:, j:j + 1]).any(axis=1).all()
