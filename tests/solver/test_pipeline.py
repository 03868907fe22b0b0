"""End to end on the coarse pelvis: bundle round trip, self-score, exact inverse, equilibrium."""
import json

import numpy as np
import pytest
import scipy.sparse as sp

from solver.anatomy import build_anatomy, export_anatomy
from solver.bundle import BundleReader, read_bundle
from solver.labels import PELVIS_LABELS
from solver.pipeline import build_case, simulate
from solver.scene import GridSpec, MeshSettings, Scene
from solver.scoring import CaseTruth, truth_self_score

GRID = GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0))


BOX = 16.0  # one coarse cell of mechanical box beyond the ROI keeps these cases fast (suites use the default)


def _scene(**kw):
    base = dict(case_id="tiny-exp1", suite="tiny", grid=GRID,
                mesh=MeshSettings(coarse_voxels=4, levels=[2.0, 1.0], box_margin_mm=BOX))
    base.update(kw)
    return Scene(**base)


@pytest.fixture(scope="module")
def surface_case(tmp_path_factory):
    sc = _scene()
    return sc, build_case(sc, tmp_path_factory.mktemp("cases"), progress=False)


@pytest.fixture(scope="module")
def pressure_case(tmp_path_factory):
    sc = _scene(case_id="tiny-exp2", load={"kind": "pressure", "bladder_pressure_kPa": -0.3},
                mesh=MeshSettings(coarse_voxels=4, levels=[1.0], box_margin_mm=BOX))
    return sc, build_case(sc, tmp_path_factory.mktemp("cases"), progress=False)


def test_bundle_round_trip_and_stats(surface_case):
    sc, path = surface_case
    assert path.name == "tiny-exp1.h5" and path.parent.name == "tiny"
    b = read_bundle(path)
    assert b.case_id == sc.case_id and b.suite == "tiny"
    assert b.forward.dtype == np.float32 and b.forward.shape == GRID.to_grid().shape + (3,)
    for key in ("suite", "case_id", "split", "visibility"):
        assert key in b.scene
    assert b.scene["load"]["kind"] == "surface" and b.scene["load"]["scale"] == 1.0
    assert Scene.model_validate(b.scene) == sc          # the recorded scene rebuilds this case
    s = b.stats
    assert s["dof"] == 3 * len(b.mesh_nodes) and s["iterations"] > 0 and s["residual"] < 1e-6
    assert s["mesh_quality"]["n_inverted"] == 0 and s["mesh_quality"]["min_dihedral_deg"] > 40
    for organ in ("prostate", "bladder", "rectum"):
        assert s["mesh_label_dice"][organ] > 0.95
    assert s["estimated_discretization_error_mm"] is not None and s["discretization"]["levels"]
    assert s["min_det_jacobian"] > 0 and s["folding"] is False
    assert {"anatomy", "mesh_and_solve", "truth_fields", "images", "total"} <= set(s["timings"])
    assert set(b.material_table) >= {"1", "3", "4", "6"}
    assert b.material_table["3"] == {"name": "prostate", "E_kPa": 40.0, "nu": 0.4}
    assert b.valid.any() and not b.valid.all()
    # independent noise: the deformed image is not the reference image resampled without noise
    assert not np.allclose(b.reference_image, b.deformed_image)


def test_self_score_is_what_the_service_computes(surface_case):
    _, path = surface_case
    with BundleReader(path) as r:
        truth = CaseTruth.from_bundle(r)
        recorded = r.stats["truth_self_score"]
    again = json.loads(json.dumps(truth_self_score(truth)))
    assert again == recorded
    assert recorded["prostate"]["mean"] < 0.05


def test_valid_mask_is_exactly_the_meshed_elastic_voxels(surface_case):
    sc, path = surface_case
    b = read_bundle(path)
    roles = {lid: m.role for lid, m in sc.materials.items()}
    non_elastic = [lid for lid, r in roles.items() if r != "elastic"]
    assert {"rigid", "lumen", "outside"} <= set(roles.values())
    present = set(np.unique(b.reference_labels).tolist())
    assert set(non_elastic) & present                                  # there is something to exclude
    assert not (b.valid & np.isin(b.reference_labels, non_elastic)).any()
    # valid is exactly meshed & elastic, with "meshed" located independently from the stored mesh
    from solver.raster import locate_voxels
    ti, _ = locate_voxels(b.mesh_nodes, b.mesh_tets, b.grid)
    elastic_ids = [lid for lid, r in roles.items() if r == "elastic"]
    assert np.array_equal(b.valid, (ti >= 0) & np.isin(b.reference_labels, elastic_ids))
    scored = set(b.stats["truth_self_score"])
    elastic_present = {sc.materials[lid].name for lid in elastic_ids if (b.valid & (b.reference_labels == lid)).any()}
    assert scored == elastic_present | {"domain", "periprostatic", "moving"}  # + the derived regions
    assert "bone" not in scored and "bladder_lumen" not in scored and "outside" not in scored


def _p1_at(nodes, tets, values, points):
    from solver.raster import interpolate_p1, locate_points
    ti, bary = locate_points(nodes, tets, points)
    return interpolate_p1(ti, bary, tets, values), ti >= 0


def test_exact_inverse_identity_on_the_pelvis_mesh(surface_case):
    _, path = surface_case
    b = read_bundle(path)
    x = b.grid.voxel_centers()[b.valid]
    u, ok = _p1_at(b.mesh_nodes, b.mesh_tets, b.mesh_displacement, x)
    assert ok.all()
    assert np.abs(u - b.forward[b.valid]).max() < 1e-4            # stored forward = P1 field (float32)
    y = x + u
    back, ok2 = _p1_at(b.mesh_nodes + b.mesh_displacement, b.mesh_tets, b.mesh_nodes, y)
    assert ok2.mean() > 0.999
    assert np.abs(back[ok2] - x[ok2]).max() <= 1e-4                 # x + u(x) + w(x + u(x)) = x
    # the stored inverse: at deformed-grid voxels y inside the deformed mesh, w(y) = X(y) - y exactly
    yv = b.grid.voxel_centers().reshape(-1, 3)
    X, inside = _p1_at(b.mesh_nodes + b.mesh_displacement, b.mesh_tets, b.mesh_nodes, yv)
    assert inside.sum() > 0.5 * b.valid.sum()
    w = b.inverse.reshape(-1, 3)[inside]
    assert np.abs(w - (X[inside] - yv[inside])).max() < 1e-4        # float32 storage


def _own_stiffness(nodes, tets, E, nu):
    """Independent P1 elasticity assembly (not the solver's)."""
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    P = nodes[tets]
    A = np.concatenate([np.ones(P.shape[:2] + (1,)), P], axis=2)
    inv = np.linalg.inv(A)
    G = np.transpose(inv[:, 1:, :], (0, 2, 1))                      # (M, 4 nodes, 3) gradients
    V = np.abs(np.linalg.det(A)) / 6.0
    dot = np.einsum("mai,mbi->mab", G, G)
    Ke = (lam[:, None, None, None, None] * np.einsum("mai,mbj->maibj", G, G)
          + mu[:, None, None, None, None] * (np.einsum("maj,mbi->maibj", G, G)
                                             + np.einsum("mab,ij->maibj", dot, np.eye(3))))
    Ke *= V[:, None, None, None, None]
    dof = 3 * tets[:, :, None] + np.arange(3)                        # (M, 4, 3)
    rows = np.broadcast_to(dof[:, :, :, None, None], Ke.shape).ravel()
    cols = np.broadcast_to(dof[:, None, None, :, :], Ke.shape).ravel()
    n = 3 * len(nodes)
    return sp.csr_matrix((Ke.ravel(), (rows, cols)), shape=(n, n))


@pytest.mark.parametrize("which", ["surface_case", "pressure_case"])
def test_equilibrium_with_an_independent_assembly(which, request):
    _, path = request.getfixturevalue(which)
    b = read_bundle(path)
    table = b.material_table
    E = np.array([table[str(m)]["E_kPa"] for m in b.mesh_material])
    nu = np.array([table[str(m)]["nu"] for m in b.mesh_material])
    K = _own_stiffness(b.mesh_nodes, b.mesh_tets.astype(np.int64), E, nu)
    r = (K @ b.mesh_displacement.ravel()).reshape(-1, 3)
    busy = np.zeros(len(b.mesh_nodes), bool)
    busy[b.mesh_constrained] = True
    busy[b.mesh_loaded] = True
    free = ~busy
    assert free.sum() > 0.5 * len(free)
    scale = np.abs(r[busy]).max()
    assert scale > 0
    assert np.abs(r[free]).max() <= 1e-5 * scale
    if which == "pressure_case":
        assert len(b.mesh_loaded) > 0
        # inward pressure: the bladder lumen shrinks
        lum = b.mesh_loaded
        c = b.mesh_nodes[lum].mean(axis=0)
        radial = np.einsum("ij,ij->i", b.mesh_displacement[lum], b.mesh_nodes[lum] - c)
        assert radial.mean() < 0


def test_imported_anatomy_gives_the_same_case(tmp_path):
    sc = _scene(case_id="tiny-imp", mesh=MeshSettings(coarse_voxels=4, levels=[1.0], box_margin_mm=BOX))
    anat = build_anatomy(sc)
    lp, ip = export_anatomy(anat, tmp_path)
    d = sc.resolved()
    d["anatomy"] = {"kind": "imported", "labels_path": str(lp), "image_path": str(ip),
                    "label_names": dict(PELVIS_LABELS)}
    imp = Scene.model_validate(d)
    a = simulate(sc, progress=False).case
    b = simulate(imp, progress=False).case
    for name in ("forward", "inverse", "valid", "reference_image", "deformed_image", "deformed_labels"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert b.scene["anatomy"]["kind"] == "imported" and b.scene["grid"] == a.scene["grid"]


def test_exp1_is_linear_at_x1_and_moves_the_prostate(surface_case):
    """Experiment 1 at x1: volume p99 principal strain within the linear limit, prostate moves mm."""
    from solver.casestats import LINEAR_STRAIN_LIMIT
    _, path = surface_case
    st = BundleReader(path).stats
    assert st["p99_principal_strain"] <= LINEAR_STRAIN_LIMIT and st["linear_regime"]
    assert not st["folding"]
    assert st["prostate_mean_displacement_mm"] >= 1.5


def test_ladder_strain_grows_linearly_and_is_flagged():
    """The same mesh under x1 and x2: strain and prostate motion double; x2 leaves the linear regime."""
    from solver.casestats import LINEAR_STRAIN_LIMIT, element_strain, volume_percentile
    from solver.levels import solve_level
    sc = _scene(mesh=MeshSettings(coarse_voxels=4, levels=[2.0], select_level=False, box_margin_mm=BOX))
    anat = build_anatomy(sc)
    out = {}
    for s in (1.0, 2.0):
        sol = solve_level(sc, anat, 2.0, load=sc.load.model_copy(update={"scale": s}))
        m = sol.mesh
        roi = m.tets[m.in_roi]                       # the image ROI, not the mechanical box's padding
        out[s] = (volume_percentile(element_strain(m.nodes, roi, sol.u), m.nodes, roi),
                  float(np.linalg.norm(sol.u[m.sets["prostate"]], axis=1).mean()))
    assert out[2.0][0] == pytest.approx(2.0 * out[1.0][0], rel=1e-3)
    assert out[2.0][1] == pytest.approx(2.0 * out[1.0][1], rel=1e-3)
    assert out[1.0][0] <= LINEAR_STRAIN_LIMIT < out[2.0][0]


def test_truth_uncertainty_per_scored_region(surface_case):
    """Every scored region gets the largest of discretization, box and interpolation-floor terms."""
    _, path = surface_case
    s = BundleReader(path).stats
    u, parts, self_score = s["truth_uncertainty_mm"], s["truth_uncertainty_parts_mm"], s["truth_self_score"]
    assert set(u) == set(self_score) and "prostate" in u
    chosen = next(lv for lv in s["discretization"]["levels"]
                  if lv["fine_voxels"] == s["discretization"]["chosen_fine_voxels"])
    box, disc = s["box_sensitivity"]["regions"], chosen["region_estimates_mm"]
    for r, v in u.items():
        assert v == pytest.approx(max(x for x in parts[r].values() if x is not None))
        # a region without its own box or discretization figure (periprostatic, moving: defined by
        # distance and motion, not by a label) takes the largest of the regions that have one
        assert v >= self_score[r]["p95"]
        assert v >= box[r]["mean"] if r in box else v >= max(b["mean"] for b in box.values())
        assert v >= disc[r] if r in disc else v >= max(disc.values())
    assert s["discretization_estimate_kind"].startswith("uniform refinement")
    assert s["box_sensitivity"]["growth_mm"] == 32.0 and s["mesh"]["box_margin_mm"] == BOX
