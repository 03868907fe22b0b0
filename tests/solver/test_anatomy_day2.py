"""Day-2 anatomy from the generator (paper 3.1 without the inverse crime) and the match load on it."""
import numpy as np
import pytest

from solver import labels as L
from solver.anatomy import build_anatomy, build_day2
from solver.anatomy.organs import day2_pose
from solver.anatomy.pelvis import sacrum_y0, draw_patient
from solver.loads import surface_displacements
from solver.matching import day2_load, day2_targets
from solver.mesh import build_mesh
from solver.scene import Filling, GridSpec, MatchLoad, MeshSettings, Scene, ShapeParams

GRID = GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))


def _scene(load=None, seed=0):
    return Scene(case_id="d2", grid=GRID, anatomy={"kind": "synthetic", "seed": seed},
                 load=load or MatchLoad(), mesh=MeshSettings(coarse_voxels=4, levels=[1.0], select_level=False))


def _pose(day1, day2, seed=0):
    pt, _ = draw_patient(seed, ShapeParams())
    pt.sacrum_y0 = sacrum_y0(seed, ShapeParams())
    return day2_pose(pt, day1, day2)


def test_same_filling_is_the_identity():
    R, t, _, _ = _pose(Filling(), Filling())
    assert np.allclose(R, np.eye(3)) and np.allclose(t, 0.0)
    sc = _scene(day2_load(None, Filling().model_dump()))
    assert np.array_equal(build_day2(sc).labels, build_anatomy(sc).labels)


def test_rectal_filling_pushes_the_prostate_anteriorly_more_with_more_gas():
    shifts = [_pose(Filling(), Filling(rectum_distension_mm=d))[1][1] for d in (2.0, 5.0, 8.0)]
    assert shifts[0] < 0 and shifts[2] < shifts[1] < shifts[0]      # -y is anterior
    R, _, _, info = _pose(Filling(), Filling(rectum_distension_mm=8.0))
    assert np.allclose(R @ R.T, np.eye(3)) and abs(np.linalg.det(R) - 1) < 1e-12   # rigid
    assert info["base_shift_mm"][1] < info["apex_shift_mm"][1]   # base pushed more: turns about the apex


def test_day2_is_the_same_patient_with_a_new_filling():
    sc = _scene(day2_load(None, {"bladder_volume_ml": 250.0, "rectum_distension_mm": 6.0}))
    d1, d2 = build_anatomy(sc), build_day2(sc)
    assert np.array_equal(d1.labels == L.BONE, d2.labels == L.BONE)          # bones never move
    organs = (L.PROSTATE, L.BLADDER, L.BLADDER_LUMEN, L.RECTUM, L.RECTUM_LUMEN)
    away = ~np.isin(d1.labels, organs) & ~np.isin(d2.labels, organs)
    for lid in (L.OBTURATOR_INTERNUS, L.GLUTEUS, L.ILIOPSOAS, L.LEVATOR_ANI):   # painted from the patient only
        assert np.array_equal((d1.labels == lid) & away, (d2.labels == lid) & away)
    v = lambda a, lid: (a.labels == lid).sum() * 64e-3  # noqa: E731
    assert v(d2, L.BLADDER_LUMEN) > 1.4 * v(d1, L.BLADDER_LUMEN)
    assert v(d2, L.RECTUM_LUMEN) > 1.3 * v(d1, L.RECTUM_LUMEN)
    # the prostate keeps its volume and moves as the pose says (centroid within a voxel)
    assert abs(v(d2, L.PROSTATE) / v(d1, L.PROSTATE) - 1) < 0.1
    pose = d2.params["day2_prostate_pose"]
    R, t, piv = (np.asarray(pose[k]) for k in ("R", "t_mm", "pivot_mm"))
    x = d1.grid.voxel_centers()
    c1, c2 = x[d1.labels == L.PROSTATE].mean(axis=0), x[d2.labels == L.PROSTATE].mean(axis=0)
    assert np.linalg.norm(R @ (c1 - piv) + piv + t - c2) < 4.0
    assert np.linalg.norm(c2 - c1) > 4.0
    from scipy import ndimage
    near = ndimage.binary_dilation(d2.labels == L.PROSTATE) & (d2.labels != L.PROSTATE)
    assert not np.isin(d2.labels[near], (L.BLADDER, L.RECTUM, L.BONE)).any()   # still free on day 2


def test_matching_to_the_same_day_prescribes_nothing():
    sc = _scene(day2_load(None, Filling().model_dump()))
    anat = build_anatomy(sc)
    mesh = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)
    nodes, vals, info = surface_displacements(mesh, anat.labels, anat.grid, sc.load, target_labels=day2_targets(sc))
    assert nodes.size > 100 and np.abs(vals).max() < 1e-12


def test_match_load_moves_the_walls_towards_day2():
    sc = _scene()
    anat = build_anatomy(sc)
    mesh = build_mesh(anat.labels, anat.grid, sc.materials, sc.mesh, 1.0)
    target = day2_targets(sc)
    nodes, vals, info = surface_displacements(mesh, anat.labels, anat.grid, sc.load, target_labels=target)
    x = mesh.nodes[nodes]
    pc = np.asarray(anat.params["prostate_center_mm"])
    behind = (np.abs(x[:, 0] - pc[0]) < 12) & (np.abs(x[:, 2] - pc[2]) < 10) & (x[:, 1] > pc[1]) \
        & np.isin(nodes, mesh.sets["rectum_outer"])
    assert behind.sum() > 3 and vals[behind, 1].mean() < -3.0     # the anterior rectal wall moves anteriorly
    # bladder-neck nodes near the prostate are left free
    pinned = sc.load.model_copy(update={"bladder_neck_free_mm": 0.0})
    _, _, info0 = surface_displacements(mesh, anat.labels, anat.grid, pinned, target_labels=target)
    assert info["bladder"]["n_nodes"] < info0["bladder"]["n_nodes"]


def test_imported_anatomy_has_no_generator_day2(tmp_path):
    from solver.anatomy import export_anatomy
    sc = _scene()
    lp, ip = export_anatomy(build_anatomy(sc), tmp_path)
    d = sc.model_dump(mode="json")
    d["anatomy"] = {"kind": "imported", "labels_path": str(lp), "image_path": str(ip),
                    "label_names": {str(k): v for k, v in L.PELVIS_LABELS.items()}}
    imp = Scene.model_validate(d)
    with pytest.raises(ValueError, match="synthetic generator"):
        build_day2(imp)


def test_the_days_shape_leans_the_dome_over_a_fixed_neck_and_bulges_the_rectum_to_one_side():
    """Day 2 is not a scaled day 1: the dome leans (the neck stays), the aspect changes at a kept volume,
    the rectal distension bulges sideways and a gas pocket widens the lumen where it is drawn."""
    grid = GridSpec(size=(96, 72, 88), spacing=(2.0, 2.0, 2.0))

    def anat(**day2):
        sc = Scene(case_id="d2", grid=grid, anatomy={"kind": "synthetic", "seed": 0},
                   load=day2_load(None, {"bladder_volume_ml": 220.0, "rectum_distension_mm": 8.0, **day2}),
                   mesh=MeshSettings(coarse_voxels=8, levels=[2.0], select_level=False))
        return build_day2(sc)

    x = grid.to_grid().voxel_centers()
    plain, lean = anat(), anat(bladder_lean_mm=(12.0, -8.0))
    blad = lambda a: np.isin(a.labels, (L.BLADDER, L.BLADDER_LUMEN))  # noqa: E731
    zb = x[blad(plain)][:, 2]
    lo, hi = np.quantile(zb, [0.1, 0.9])

    def centroid(a, top):
        m = blad(a) & ((x[..., 2] >= hi) if top else (x[..., 2] <= lo))
        return x[m].mean(axis=0)
    dome = centroid(lean, True) - centroid(plain, True)
    neck = centroid(lean, False) - centroid(plain, False)
    assert dome[0] > 0.6 * 12.0 and dome[1] < -0.6 * 8.0       # the dome went where it leans (+x, anterior)
    assert np.abs(neck[:2]).max() < 2.0                         # the neck did not (a voxel's worth)
    assert abs(blad(lean).sum() / blad(plain).sum() - 1.0) < 0.03

    wide = anat(bladder_aspect=(1.2, 1.0, 0.9))
    ext = lambda a, k: np.ptp(x[a.labels == L.BLADDER_LUMEN][:, k])  # noqa: E731
    assert ext(wide, 0) > ext(plain, 0) + 4.0 and ext(wide, 2) < ext(plain, 2)
    vol = lambda a: (a.labels == L.BLADDER_LUMEN).sum()  # noqa: E731
    assert abs(vol(wide) / vol(plain) - 1.0) < 0.03              # same urine, another shape

    side = anat(rectum_lateral_mm=6.0)
    pocket = anat(rectum_pocket_mm=5.0, rectum_pocket_center_mm=50.0, rectum_pocket_length_mm=20.0)
    pt, _ = draw_patient(0, ShapeParams())
    zc = pt.pc[2] + Filling(rectum_distension_mm=8.0).rectum_distension_center_mm   # the bump's centre
    sl = np.abs(x[..., 2] - zc) <= 4.0
    rect = lambda a: np.isin(a.labels, (L.RECTUM, L.RECTUM_LUMEN)) & sl  # noqa: E731
    assert x[rect(side)][:, 0].mean() - x[rect(plain)][:, 0].mean() > 0.6 * 6.0
    at = np.abs(x[..., 2] - (pt.pc[2] + 50.0)) <= 4.0
    lumen = lambda a, m: ((a.labels == L.RECTUM_LUMEN) & m).sum()  # noqa: E731
    assert lumen(pocket, at) > 1.3 * lumen(plain, at)
    assert abs(lumen(pocket, sl) / lumen(plain, sl) - 1.0) < 0.1     # far from the pocket: as before
