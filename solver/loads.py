"""Boundary conditions and loads of a pelvis case (scene.load).

- ``surface`` (experiment 1): Dirichlet displacement on the bladder and rectum surface
  nodes (outer surface and lumen side), either a smooth parametric organ change (bladder
  filling about the bladder base, rectal distension with the posterior wall on the sacrum;
  one field for both organs and both sides of each wall, see ``parametric_displacement``;
  it replaced voxel-normal offsets tapered over 12 mm near bone, ROI boundary and the
  other organ, whose taper gradient and staircase normals put the volume p99 strain of
  experiment 1 at 0.19-0.22) or
  matched to a target label map: each surface node moves by P_target(x) - P_source(x),
  the closest points on the target and source voxel-face surfaces (sampled 4 x 4 per
  face), so the staircase of both label maps cancels. Or matched to target surface point
  sets (surface meshes): each node goes to its closest target point.
- ``match`` (experiment 1 as the paper's section 3.1): ``surface`` matching to the target label map
  of a day-2 anatomy that the anatomy generator draws at another filling (``solver.matching.day2_load``,
  ``day2_targets``); the pipeline passes that map as ``target_labels``.
- ``pressure`` (experiment 2): bladder lumen pressure in kPa on the lumen faces (constant, or
  with a linear gradient ``gradient_per_mm``),
  oriented so that p > 0 inflates the bladder (see scene.PressureLoad).
- ``scale`` multiplies every load. Bones and the outer ROI boundary are fixed (u = 0);
  a prescribed node on them keeps u = 0 (the default ROI leaves >= 40 mm of tissue around
  the driven organs, so this rarely happens).
- The prostate never gets a boundary condition: organ-surface nodes that belong to a
  prostate tet are left free (it moves only through the tissue).
- An organ-surface node whose prescribed motion alone folds an element of prescribed nodes only
  (a wall pressed onto a bone) is released (``release_prescribed_folds``; counted in
  ``info["released_nodes"]``): no model could unfold that element.

The module runs past ~300 lines on purpose: the load kinds share the organ node sets and the
surface sampling, and the parametric field's docstring is its specification.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from . import labels as L
from .fields import sample_field
from .grid import Grid
from .matching import day2_load, day2_targets, free_neck, smooth_offsets  # noqa: F401  (day2_*: public here too)
from .mesh import PelvisMesh

log = logging.getLogger(__name__)

ORGANS = {"bladder": (L.BLADDER, L.BLADDER_LUMEN), "rectum": (L.RECTUM, L.RECTUM_LUMEN)}


@dataclass
class BoundaryConditions:
    fixed_nodes: np.ndarray        # (K,) int, sorted, unique
    fixed_values: np.ndarray       # (K,3) mm
    force: np.ndarray              # (3N,) mN
    loaded_nodes: np.ndarray       # (L,) int
    info: dict = field(default_factory=dict)
    face_pressure: np.ndarray | None = None  # (F,) kPa on mesh.faces["bladder_lumen"] (a pressure load)

    def fixed_dofs(self) -> tuple[np.ndarray, np.ndarray]:
        """Node-interleaved dofs 3*node+comp and their values."""
        dofs = (3 * self.fixed_nodes[:, None] + np.arange(3)).ravel()
        return dofs.astype(np.int64), self.fixed_values.reshape(-1).astype(np.float64)


def closest_surface_point(points: np.ndarray, region: np.ndarray, grid: Grid, sub: int = 4) -> np.ndarray:
    """Closest points on the voxel-face boundary of ``region`` (``sub`` x ``sub`` samples per face)."""
    pts = dense_surface_points(region, grid, sub)
    return pts[cKDTree(pts).query(points)[1]]


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _sample_scalar(vol: np.ndarray, grid: Grid, pts: np.ndarray) -> np.ndarray:
    return sample_field(np.repeat(vol[..., None].astype(np.float64), 3, axis=-1), grid, pts)[:, 0]


def rectum_centreline(labels: np.ndarray, grid: Grid, smooth_mm: float = 4.0):
    """Per axial slice: centre (x, y) and equivalent radius sqrt(area / pi) of the rectum (wall + lumen), mm.

    Returns (z, cx, cy, r) over the slices that hold rectum, smoothed along z by ``smooth_mm``.
    Axial slices are the grid's third axis (the synthetic pelvis and axis-aligned imports).
    """
    reg = np.isin(labels, ORGANS["rectum"])
    ks = np.nonzero(reg.reshape(reg.shape[0], -1).any(axis=1))[0]
    if ks.size == 0:
        return None
    xyz = grid.voxel_centers()
    px_area = float(grid.spacing[0] * grid.spacing[1])
    z, cx, cy, r = [], [], [], []
    for k in ks:
        pts = xyz[k][reg[k]]
        z.append(xyz[k, 0, 0, 2])
        cx.append(pts[:, 0].mean())
        cy.append(pts[:, 1].mean())
        r.append(np.sqrt(pts.shape[0] * px_area / np.pi))
    sig = smooth_mm / float(grid.spacing[2])
    out = [np.asarray(z, float)] + [ndimage.gaussian_filter1d(np.asarray(v, float), sig, mode="nearest")
                                     for v in (cx, cy, r)]
    return tuple(out)


def parametric_displacement(points: np.ndarray, labels: np.ndarray, grid: Grid, load) -> np.ndarray:
    """Smooth parametric organ change (mm) at ``points`` (P,3): bladder filling plus rectal distension.

    One smooth vector field over the whole pelvis, prescribed on every bladder and rectum surface
    node (outer and lumen side), so the two sides of a wall and two organs close to each other never
    get contradictory data, and no voxel normals (staircase) enter it.

    - Bladder filling (``bladder_change_mm`` = rise of the dome, ``bladder_base_descent_mm`` = descent
      of the base onto the prostate): a dilation at rate k = (rise + descent) / H about the base point
      a (bladder centroid in x, y; its lowest point in z), H the bladder height:
      V_b = (k f_lr (x-a)_x, k f_ap min((x-a)_y, 0), k (x-a)_z - descent). It grows superiorly,
      laterally and anteriorly (the posterior side rests on the rectum); the strain in the wall is
      about k. Outside the bladder it decays as exp(-d^2 / 2 lambda^2) with the distance d
      from the bladder (``bladder_decay_mm`` = lambda), which is what the rectum nodes receive.
    - Rectal distension (``rectum_distension_mm`` = growth of the diameter, i.e. the motion of the
      anterior wall): per axial slice with centre c(z) and radius r(z), the centre moves anteriorly
      by delta_r/2 and the radius grows by delta_r/2, so the posterior wall stays on the sacrum and the
      anterior wall pushes the prostate (the amplitude scales with r(z) / max r, so the narrower anal
      canal gets the same hoop strain delta_r / (2 max r)). Inside the tube the field is linear, outside it decays as a
      2D source and dipole (radial r/rho, translation (r/rho)^2). Along z it is full over the prostate
      and fades (smoothstep) to 0 ``rectum_taper_mm`` below its apex (anal canal) and above
      its base (sigmoid), so the axial shear stays about 0.75 delta_r / taper. With
      ``rectum_segments`` delta_r(z) is instead the sum of the segments' windows times their
      own distension (negative: that stretch narrows, e.g. the gas that left it).
    - ``bladder_tilt_deg`` turns the growth axis (and the frame of the fractions) away from +z;
      ``bladder_shift_mm`` adds a translation of the whole bladder (day-to-day position change).
    - ``bladder_lateral_asymmetry`` a scales the lateral growth by 1 + a on the left (+x) of the base
      point and 1 - a on the right (asymmetric filling).
    """
    pts = np.asarray(points, float)
    xyz = grid.voxel_centers()
    return _bladder_filling(pts, labels, grid, load, xyz) + _rectal_distension(pts, labels, grid, load, xyz)


def _bladder_filling(pts: np.ndarray, labels: np.ndarray, grid: Grid, load, xyz: np.ndarray) -> np.ndarray:
    """The bladder part of ``parametric_displacement`` (P, 3) mm: dilation about the base, decaying outside."""
    V = np.zeros_like(pts)
    bl = np.isin(labels, ORGANS["bladder"])
    db = float(load.bladder_change_mm)
    shift = np.asarray(getattr(load, "bladder_shift_mm", (0.0, 0.0, 0.0)), float)
    if not (bl.any() and (db != 0.0 or load.bladder_base_descent_mm != 0.0 or shift.any())):
        return V
    pb = xyz[bl]
    a = np.array([pb[:, 0].mean(), pb[:, 1].mean(), pb[:, 2].min()])
    H = max(float(pb[:, 2].max() - a[2]), 1e-6)
    R = tilt_matrix(getattr(load, "bladder_tilt_deg", (0.0, 0.0)))
    d = (pts - a) @ R                            # coordinates in the frame of the growth axis R e_z
    desc = float(load.bladder_base_descent_mm)
    rate = (db + desc) / H                       # dilation rate (strain) of the bladder
    asym = float(getattr(load, "bladder_lateral_asymmetry", 0.0))
    lat = load.bladder_lateral_fraction * (1.0 + asym * np.sign(d[:, 0]))  # continuous: 0 at d_x = 0
    V_b = np.stack([rate * lat * d[:, 0],
                    rate * load.bladder_anterior_fraction * np.minimum(d[:, 1], 0.0),
                    rate * d[:, 2] - desc], axis=1) @ R.T
    V_b += shift
    sp = np.asarray(grid.spacing, float)[::-1]
    dist = _sample_scalar(ndimage.distance_transform_edt(~bl, sampling=sp), grid, pts)
    return V + V_b * np.exp(-0.5 * (dist / load.bladder_decay_mm) ** 2)[:, None]


def _rectal_distension(pts: np.ndarray, labels: np.ndarray, grid: Grid, load, xyz: np.ndarray) -> np.ndarray:
    """The rectum part of ``parametric_displacement`` (P, 3) mm: the tube widens anteriorly, tapered in z."""
    V = np.zeros_like(pts)
    segs = list(getattr(load, "rectum_segments", None) or [])
    dr = float(load.rectum_distension_mm) if not segs else max(abs(s.distension_mm) for s in segs)
    cl = rectum_centreline(labels, grid) if dr != 0.0 else None
    if cl is None:
        return V
    z, cx, cy, r = cl
    order = np.argsort(z)  # np.interp needs increasing z; a grid with a flipped z axis gives them reversed
    z, cx, cy, r = z[order], cx[order], cy[order], r[order]
    pz = pts[:, 2]
    c = np.stack([np.interp(pz, z, cx), np.interp(pz, z, cy)], axis=1)
    rr = np.maximum(np.interp(pz, z, r), 1e-6)
    narrow = rr / r.max()          # the same hoop strain along the tube (the anal canal is narrower)
    q = pts[:, :2] - c
    rho = np.maximum(np.linalg.norm(q, axis=1), 1e-9)
    inside = rho <= rr
    radial = np.where(inside[:, None], q / rr[:, None], q / rho[:, None] * (rr / rho)[:, None])
    trans = np.where(inside, 1.0, (rr / rho) ** 2)
    pr = labels == L.PROSTATE
    if pr.any():
        zp = xyz[..., 2][pr]
        z_lo, z_hi = zp.min(), zp.max()
    else:
        z_lo, z_hi = z.min() + load.rectum_taper_mm, z.max() - load.rectum_taper_mm
    L_t = max(load.rectum_taper_mm, 1e-6)
    if segs:
        zc = 0.5 * (z_lo + z_hi)
        profile = sum(s.distension_mm * _window(pz, zc + s.center_mm - 0.5 * s.length_mm,
                                                zc + s.center_mm + 0.5 * s.length_mm, L_t) for s in segs)
    else:
        profile = float(load.rectum_distension_mm) * _window(pz, z_lo, z_hi, L_t)
    amp = profile * narrow
    V[:, 0] += 0.5 * amp * radial[:, 0]
    V[:, 1] += 0.5 * amp * (radial[:, 1] - trans)
    return V


def tilt_matrix(deg) -> np.ndarray:
    """Rotation about x by deg[0], then about y by deg[1] (degrees); identity for (0, 0)."""
    ax, ay = np.deg2rad(np.asarray(deg, float))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


def _window(z: np.ndarray, lo: float, hi: float, taper: float) -> np.ndarray:
    """1 on [lo, hi], fading (smoothstep) to 0 over ``taper`` mm on either side."""
    return _smoothstep((z - (lo - taper)) / taper) * (1.0 - _smoothstep((z - hi) / taper))


def dense_surface_points(region: np.ndarray, grid: Grid, sub: int = 4) -> np.ndarray:
    """Points on the voxel faces between ``region`` and its complement, ``sub`` x ``sub`` per face."""
    off = (np.arange(sub) + 0.5) / sub - 0.5
    a, b = np.meshgrid(off, off, indexing="ij")
    a, b = a.ravel(), b.ravel()
    pts = []
    for ax in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(0, -1), slice(1, None)
        kji = np.argwhere(region[tuple(lo)] != region[tuple(hi)]).astype(np.float64)
        kji[:, ax] += 0.5
        o1, o2 = [x for x in range(3) if x != ax]
        rep = np.repeat(kji, a.size, axis=0)
        rep[:, o1] += np.tile(a, kji.shape[0])
        rep[:, o2] += np.tile(b, kji.shape[0])
        pts.append(rep)
    return grid.index_to_physical(np.concatenate(pts)[:, ::-1])


def _match_info(mode: str, matched: list, offsets: list) -> dict:
    d = np.linalg.norm(np.concatenate(offsets), axis=1) if offsets else np.zeros(0)
    return {"mode": mode, "n_nodes": int(sum(ids.size for ids in matched)),
            "mean_match_mm": float(d.mean()) if d.size else 0.0}


def _organ_nodes(mesh: PelvisMesh, organ: str) -> tuple[np.ndarray, np.ndarray]:
    return mesh.sets[f"{organ}_outer"], mesh.sets[f"{organ}_lumen_side"]


def _without_prostate(mesh: PelvisMesh, nodes: np.ndarray) -> np.ndarray:
    return np.setdiff1d(nodes, mesh.sets.get("prostate", np.zeros(0, np.int32)))


def surface_displacements(mesh: PelvisMesh, labels: np.ndarray, grid: Grid, load,
                          target_labels: np.ndarray | None = None,
                          target_surfaces: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(nodes, values (K,3)) of the surface-driven Dirichlet data, before scaling.

    ``target_surfaces`` (``{"bladder_outer": (P,3), "bladder_lumen": ..., "rectum_outer": ...,
    "rectum_lumen": ...}``, dense points of target surface meshes) takes precedence over
    ``target_labels``: each surface node goes to its closest target point.
    """
    nodes_all, vals_all, info = [], [], {}
    for organ, (wall, lumen) in ORGANS.items():
        outer, inner = _organ_nodes(mesh, organ)
        outer, inner = _without_prostate(mesh, outer), _without_prostate(mesh, inner)
        if target_surfaces is not None:
            matched, offsets = _match_target_surfaces(mesh, organ, outer, inner, target_surfaces)
            info[organ] = _match_info("target surfaces", matched, offsets)
        elif target_labels is None:
            ids = _parametric_nodes(mesh, organ, labels, grid, load, np.union1d(outer, inner))
            matched, offsets = [ids], [parametric_displacement(mesh.nodes[ids], labels, grid, load)]
            info[organ] = {"mode": "parametric", "bladder_change_mm": float(load.bladder_change_mm),
                           "rectum_distension_mm": float(load.rectum_distension_mm), "n_nodes": int(ids.size)}
        else:
            matched, offsets = _match_target_labels(mesh, organ, (wall, lumen), outer, inner, labels, grid, load,
                                                    target_labels)
            info[organ] = _match_info("target", matched, offsets)
        nodes_all += matched
        vals_all += offsets
    nodes = np.concatenate(nodes_all) if nodes_all else np.zeros(0, np.int64)
    vals = np.concatenate(vals_all) if vals_all else np.zeros((0, 3))
    # a node shared by both organs keeps its first value
    nodes, first = np.unique(nodes, return_index=True)
    return nodes, vals[first], info


def _match_target_surfaces(mesh: PelvisMesh, organ: str, outer, inner, target_surfaces) -> tuple[list, list]:
    """Each outer / lumen-side node of ``organ`` to its closest point of the target surface; (node ids, offsets mm)."""
    matched, offsets = [], []  # this organ's own, so its figures never mix in the other organ's
    for ids, key in ((outer, f"{organ}_outer"), (inner, f"{organ}_lumen")):
        pts = target_surfaces.get(key)
        if ids.size == 0 or pts is None or len(pts) == 0:
            continue
        _, j = cKDTree(pts).query(mesh.nodes[ids])
        matched.append(ids)
        offsets.append(pts[j] - mesh.nodes[ids])
    return matched, offsets


def _parametric_nodes(mesh: PelvisMesh, organ: str, labels, grid: Grid, load, ids: np.ndarray) -> np.ndarray:
    """The organ's driven nodes: the bladder neck on the prostate base is left free (it follows the prostate)."""
    if organ == "bladder" and load.bladder_neck_free_mm > 0 and (labels == L.PROSTATE).any():
        sp = np.asarray(grid.spacing, float)[::-1]
        dp = ndimage.distance_transform_edt(labels != L.PROSTATE, sampling=sp)
        ids = ids[_sample_scalar(dp, grid, mesh.nodes[ids]) > load.bladder_neck_free_mm]
    return ids


def _match_target_labels(mesh: PelvisMesh, organ: str, organ_labels, outer, inner, labels, grid: Grid, load,
                         target_labels) -> tuple[list, list]:
    """Offsets P_target(x) - P_source(x) of the closest voxel-face surface points; (node ids, offsets mm)."""
    wall, lumen = organ_labels
    matched, offsets = [], []
    if organ == "bladder":
        outer, inner = (free_neck(mesh, labels, grid, ids, getattr(load, "bladder_neck_free_mm", 0.0))
                        for ids in (outer, inner))
    for ids, src, dst in ((outer, np.isin(labels, (wall, lumen)), np.isin(target_labels, (wall, lumen))),
                          (inner, labels == lumen, target_labels == lumen)):
        if ids.size == 0:
            continue
        if not dst.any():
            raise ValueError(f"target label map has no {organ} surface to match")
        x = mesh.nodes[ids]
        matched.append(ids)
        offsets.append(closest_surface_point(x, dst, grid) - closest_surface_point(x, src, grid))
    sm = getattr(load, "smooth_mm", 0.0)
    if sm > 0 and matched:
        offsets = smooth_offsets(mesh.nodes, matched, offsets, sm)
    return matched, offsets


def release_prescribed_folds(nodes: np.ndarray, tets: np.ndarray, zero_nodes: np.ndarray, sn: np.ndarray,
                             sv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Organ-surface nodes ``sn`` (values ``sv``, mm) without those whose prescribed motion alone folds an
    element whose four nodes are all prescribed (with the fixed ``zero_nodes``): (sn, sv, released nodes).

    Such an element (a wall one element thick pressed onto a bone, or two walls pressed together) is
    decided by the data alone, and no model unfolds it. Its organ-surface nodes are released and move
    with the tissue: the fixed neighbour wins, as a node on both a bone and an organ keeps u = 0. Each
    round releases at least one node (an element of fixed nodes only does not move), so it ends; on data
    that fold nothing it releases nothing and changes nothing.
    """
    from .hyperelastic import prescribed_folds

    released = []
    zero_nodes = np.asarray(zero_nodes, np.int64)
    while sn.size:
        fixed = np.concatenate([zero_nodes, sn])
        vals = np.concatenate([np.zeros((zero_nodes.size, 3)), sv])
        bad = prescribed_folds(nodes, tets, (3 * fixed[:, None] + np.arange(3)).ravel(), vals.ravel())
        if bad.size == 0:
            break
        drop = np.isin(sn, tets[bad].ravel())
        released.append(sn[drop])
        sn, sv = sn[~drop], sv[~drop]
    out = np.concatenate(released) if released else np.zeros(0, np.int64)
    if out.size:
        log.info("released %d organ-surface node(s) whose prescribed motion alone folds an element", out.size)
    return sn, sv, np.sort(out)


def boundary_conditions(mesh: PelvisMesh, labels: np.ndarray, grid: Grid, load,
                        target_labels: np.ndarray | None = None,
                        target_surfaces: dict[str, np.ndarray] | None = None) -> BoundaryConditions:
    """Fixed bones and ROI boundary plus the scene's (scaled) load."""
    n = mesh.n_nodes
    zero_nodes = np.union1d(mesh.sets["bone"], mesh.sets["roi_boundary"])
    force = np.zeros(3 * n)
    loaded = np.zeros(0, np.int32)
    face_p = None
    info: dict = {"kind": load.kind, "scale": float(load.scale)}
    if load.kind == "match" and target_labels is None and target_surfaces is None:
        raise ValueError("a match load needs the day-2 target label map (solver.loads.day2_targets)")
    if load.kind in ("surface", "match"):
        if target_surfaces is None and target_labels is None and getattr(load, "target_labels_path", None):
            import SimpleITK as sitk
            timg = sitk.ReadImage(str(load.target_labels_path))
            diff = grid.mismatch(Grid.from_sitk(timg))
            if diff:
                raise ValueError(f"target label map {load.target_labels_path} is not on the case grid: {diff}")
            target_labels = sitk.GetArrayFromImage(timg).astype(np.uint8)
        sn, sv, sinfo = surface_displacements(mesh, labels, grid, load, target_labels, target_surfaces)
        info.update(sinfo)
        keep = ~np.isin(sn, zero_nodes)          # bone / ROI boundary win
        sn, sv = sn[keep], sv[keep] * load.scale
        sn, sv, released = release_prescribed_folds(mesh.nodes, mesh.tets, zero_nodes, sn, sv)
        info["released_nodes"] = int(released.size)
        nodes = np.concatenate([zero_nodes, sn])
        vals = np.concatenate([np.zeros((zero_nodes.size, 3)), sv])
        info["max_prescribed_mm"] = float(np.linalg.norm(sv, axis=1).max()) if sv.size else 0.0
    elif load.kind == "pressure":
        from .fem import pressure_load
        faces = mesh.faces["bladder_lumen"]
        if faces.shape[0] == 0:
            raise ValueError("bladder pressure load, but the mesh has no bladder lumen faces")
        p = load.bladder_pressure_kPa * load.scale
        g = np.asarray(getattr(load, "gradient_per_mm", (0.0, 0.0, 0.0)), float)
        if g.any():  # non-uniform: p (1 + g . (c - c_lumen)) per face
            c = mesh.nodes[faces].mean(axis=1)
            face_p = p * (1.0 + (c - c.mean(axis=0)) @ g)
        else:
            face_p = np.full(faces.shape[0], float(p))
        force = pressure_load(mesh.nodes, faces, face_p)
        loaded = np.unique(faces).astype(np.int32)
        nodes, vals = zero_nodes, np.zeros((zero_nodes.size, 3))
        info.update(pressure_kPa=float(p), face_pressure_kPa=[float(face_p.min()), float(face_p.max())],
                    n_faces=int(faces.shape[0]),
                    total_force_mN=float(np.linalg.norm(force.reshape(-1, 3).sum(axis=0))))
    else:
        raise ValueError(f"unknown load kind {load.kind!r}")
    order = np.argsort(nodes, kind="stable")
    nodes, vals = nodes[order], vals[order]
    info["n_fixed_nodes"] = int(nodes.size)
    info["n_loaded_nodes"] = int(loaded.size)
    return BoundaryConditions(fixed_nodes=nodes.astype(np.int32), fixed_values=vals, force=force,
                              loaded_nodes=loaded, info=info, face_pressure=face_p)
