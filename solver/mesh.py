"""Multi-material tetrahedral mesh from a label volume (synthetic or imported alike).

One module on purpose: the box, its refinement and the material/set extraction are one route.

Route: structured Kuhn (Freudenthal) tetrahedra of the grid's box at ``coarse_voxels``,
refined by scikit-fem's longest-edge bisection (``MeshTet.refined(marked)``) wherever a
tet lies near a material interface or near the prostate, until the cube edge there is
the level's fine size. A level below one voxel refines only within
``subvoxel_margin_mm`` of the prostate (the scored organ whose field converges slowest);
everywhere else it stops at one voxel. The mesh lives in index space with nodes on voxel corners, so
at a fine size of one voxel or less every fine tet lies inside one voxel and its
material (the label at its centroid) equals the voxel label; bone interfaces get ``bone_factor`` x
the level above one voxel and the level itself at or below it, so those levels share one geometry.
Bisection of Kuhn cells keeps the tets in a few similarity classes, so quality does not degrade with
depth.

Bones (role ``rigid``), lumens (``lumen``) and ``outside`` tets are removed: bones are
zero-displacement boundaries, lumens hollow cavities (free or pressurised walls).

The mechanical box is the grid's box grown by ``box_margin_mm`` on every side, in cells that are
never refined and take the nearest ROI label (the anatomy at the ROI faces continues outward):
coarse cells growing ``box_grading`` x outward (``padding_widths``; 1: whole coarse cells). Its
faces (``sets["roi_boundary"]``) are fixed. Organ surface sets and lumen
faces, where loads go, are kept inside the image ROI only. ``PelvisMesh.in_roi`` marks the tets
of the image ROI, over which strain statistics are taken.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse

from . import labels as L
from .grid import Grid
from .p1 import signed_volumes

log = logging.getLogger(__name__)
logging.getLogger("skfem.mesh.mesh").setLevel(logging.ERROR)  # its C_CONTIGUOUS notices

SQRT3_2 = np.sqrt(3.0) / 2.0


@dataclass
class PelvisMesh:
    nodes: np.ndarray                 # (N,3) physical mm, reference configuration
    tets: np.ndarray                  # (M,4) int32, positively oriented in physical space
    material: np.ndarray              # (M,) uint8 label id of each tet
    fine_voxels: float
    sets: dict[str, np.ndarray] = field(default_factory=dict)   # node index sets
    faces: dict[str, np.ndarray] = field(default_factory=dict)  # (F,3) oriented face sets
    info: dict = field(default_factory=dict)
    in_roi: np.ndarray | None = None  # (M,) bool: tet centroid inside the image ROI (not the box padding)

    @property
    def n_nodes(self) -> int:
        """Number of mesh nodes, N of ``nodes`` (N, 3)."""
        return int(self.nodes.shape[0])

    @property
    def n_tets(self) -> int:
        """Number of tetrahedra, M of ``tets`` (M, 4)."""
        return int(self.tets.shape[0])


def _sample_nearest(vol: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """vol (Z,Y,X) at continuous indices (n,3) in (i,j,k) order, nearest voxel, clipped."""
    ii = np.rint(idx).astype(np.int64)
    for a, n in enumerate(vol.shape[::-1]):
        np.clip(ii[:, a], 0, n - 1, out=ii[:, a])
    return vol[ii[:, 2], ii[:, 1], ii[:, 0]]


def material_classes(labels: np.ndarray, materials: dict) -> np.ndarray:
    """Volume of mechanical class ids: labels with equal (role, E, nu) share a class."""
    keys: dict = {}
    lut = np.zeros(256, dtype=np.int16)
    for lid in range(256):
        m = materials.get(lid)
        key = ("elastic", 1.0, 0.35) if m is None else (m.role, m.E_kPa, m.nu)
        lut[lid] = keys.setdefault(key, len(keys))
    return lut[labels]


def interface_voxels(cls: np.ndarray) -> np.ndarray:
    """Boolean (Z, Y, X) mask of voxels with a face neighbour of a different class in ``cls`` (Z, Y, X)."""
    out = np.zeros(cls.shape, bool)
    for ax in range(3):
        d = np.diff(cls, axis=ax) != 0
        sl_lo = [slice(None)] * 3
        sl_hi = [slice(None)] * 3
        sl_lo[ax] = slice(0, -1)
        sl_hi[ax] = slice(1, None)
        out[tuple(sl_lo)] |= d
        out[tuple(sl_hi)] |= d
    return out


def box_margin(settings, box_margin_mm: float | None = None) -> float:
    """The mechanical box's margin beyond the image ROI (mm): the argument, else ``settings.box_margin_mm``."""
    return float(box_margin_mm if box_margin_mm is not None else getattr(settings, "box_margin_mm", 0.0))


def padding_widths(margin: float, coarse: int, grading: float) -> np.ndarray:
    """Widths (index units) of the padding cells beyond one ROI face, from the face outward.

    ``grading`` 1: whole coarse cells, the margin rounded up. ``grading`` > 1: widths coarse * grading^i
    (a cheap far field: the cell count grows with the log of the margin) and an outer cell that takes
    the rest, so a larger margin changes only the outermost cells.
    """
    if margin <= 0:
        return np.zeros(0)
    if grading <= 1.0:
        return np.full(int(np.ceil(margin / coarse - 1e-9)), float(coarse))
    w: list[float] = []
    while sum(w) + coarse * grading ** len(w) <= margin + 1e-9:
        w.append(coarse * grading ** len(w))
    rest = margin - sum(w)
    if rest > 1e-9:
        if w and rest < 0.5 * w[-1]:
            w[-1] += rest
        else:
            w.append(rest)
    return np.asarray(w)


def _box_axes(grid: Grid, settings, margin_mm: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Node coordinates along each axis (index space) of the graded box, and the ROI's upper corner."""
    c = int(settings.coarse_voxels)
    grading = float(getattr(settings, "box_grading", 1.0) or 1.0)
    axes, roi_hi = [], []
    for n, s in zip(grid.size, grid.spacing):
        ncell = int(np.ceil(n / c))
        inner = -0.5 + c * np.arange(0, ncell + 1, dtype=np.float64)
        pad = padding_widths(margin_mm / float(s), c, grading)
        cum = np.cumsum(pad)
        axes.append(np.concatenate([inner[0] - cum[::-1], inner, inner[-1] + cum]))
        roi_hi.append(-0.5 + c * ncell)
    return axes, np.asarray(roi_hi)


def _distance_maps(labels: np.ndarray, grid: Grid, materials: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-unit distances to a material interface, to a bone interface and to the prostate."""
    cls = material_classes(labels, materials)
    rigid = np.isin(labels, [lid for lid, mat in materials.items() if mat.role == "rigid"])
    soft = cls.copy()
    soft[rigid] = cls[labels == L.SOFT_TISSUE][0] if (labels == L.SOFT_TISSUE).any() else -1
    d_if = ndimage.distance_transform_edt(~interface_voxels(soft))
    d_bone = ndimage.distance_transform_edt(~interface_voxels(rigid.astype(np.int8))) if rigid.any() \
        else np.full(labels.shape, np.inf)
    prost = labels == L.PROSTATE
    sp = np.asarray(grid.spacing, float)
    if prost.any():
        d_pr = ndimage.distance_transform_edt(~prost, sampling=sp[::-1]) / sp.min()
    else:
        d_pr = np.full(labels.shape, np.inf)
    return d_if, d_bone, d_pr


def refine_box(labels: np.ndarray, grid: Grid, materials: dict, settings, fine_voxels: float,
               box_margin_mm: float | None = None):
    """Graded Kuhn mesh of the mechanical box in index space: (p (N,3), t (M,4), rounds).

    The box is the grid's, grown by ``box_margin_mm`` (default ``settings.box_margin_mm``) on every
    side in whole coarse cells; the padding is never refined and takes the nearest ROI label.
    """
    from skfem import MeshTet

    axes, roi_hi = _box_axes(grid, settings, box_margin(settings, box_margin_mm))
    m = MeshTet.init_tensor(*axes)
    d_if, d_bone, d_pr = _distance_maps(labels, grid, materials)
    # bone interfaces get bone_factor x the level above one voxel, the level itself at or below it: the
    # levels at or below a voxel then share one geometry (organs and bones at the voxel labels), so their
    # differences converge (bones at 2 voxels there left d(1, 0.5) / d(2, 1) at 0.06 to 2.5 by region)
    bone_h = float(fine_voxels) * (settings.bone_factor if fine_voxels > 1.0 else 1.0)
    if settings.subvoxel_margin_mm is not None:
        bone_h = max(bone_h, 1.0)  # a local sub-voxel level leaves the bones at the one-voxel level's size
    sp_min = float(np.min(grid.spacing))
    margin = settings.prostate_margin_mm / sp_min
    # sub-voxel sizes are spent only in and around the prostate; elsewhere the floor is one voxel
    local_sub = settings.subvoxel_margin_mm is not None
    floor_h = max(float(fine_voxels), 1.0) if local_sub else float(fine_voxels)
    sub_margin = settings.subvoxel_margin_mm / sp_min if local_sub else 0.0
    rounds = 0
    while True:
        p, t = m.p.T, m.t.T
        h = np.cbrt(6.0 * np.abs(signed_volumes(p, t)))
        big = h > fine_voxels * 1.001
        if not big.any():
            break
        cen = p[t].mean(axis=1)
        # the padding beyond the image ROI keeps its coarse cells (refined only to keep the mesh conforming)
        in_roi = np.all((cen > -0.5) & (cen < roi_hi), axis=1)
        big &= in_roi
        above_floor = (h > floor_h * 1.001) & in_roi
        reach = SQRT3_2 * h + 0.5 + settings.band * h
        d_pr_c = _sample_nearest(d_pr, cen)
        near_if = _sample_nearest(d_if, cen) <= reach
        near_pr = d_pr_c <= reach + margin
        near_bone = in_roi & (h > bone_h * 1.001) & (_sample_nearest(d_bone, cen) <= reach)
        near_sub = big & ~above_floor & (d_pr_c <= reach + sub_margin)
        marked = np.nonzero((above_floor & (near_if | near_pr)) | near_bone | near_sub)[0]
        if marked.size == 0:
            break
        m = m.refined(marked)
        rounds += 1
    return np.ascontiguousarray(m.p.T), np.ascontiguousarray(m.t.T.astype(np.int64)), rounds


_FACE_IDX = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for a positive tet


def _pairs_packed(fl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (a, b) of the faces in ``fl`` (F,3) that are the same three nodes, by one sort of packed
    int64 keys (nodes < 2**21; a conforming mesh has no face in three tets). About 10x faster than
    ``_pairs_rows`` on a 1M-tet mesh (6.4 s -> 0.6 s on pelvis-v1's 1.7M-tet box)."""
    k = np.sort(fl, axis=1).astype(np.int64)
    key = (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]
    order = np.argsort(key)
    same = np.flatnonzero(key[order[1:]] == key[order[:-1]])
    return order[same], order[same + 1]


def _pairs_rows(fl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``_pairs_packed`` by np.unique over sorted rows (any node count)."""
    _, inv, cnt = np.unique(np.sort(fl, axis=1), axis=0, return_inverse=True, return_counts=True)
    order = np.argsort(inv.ravel(), kind="stable")
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])[cnt == 2]
    return order[first], order[first + 1]


def _face_partners(t_all: np.ndarray):
    """Faces of every tet (4M,3) oriented outward, their owner tet (4M,) and the tet across each (-1: box)."""
    M = t_all.shape[0]
    fl = t_all[:, _FACE_IDX].reshape(-1, 3)
    owner = np.repeat(np.arange(M), 4)
    partner = np.full(fl.shape[0], -1, dtype=np.int64)
    a, b = (_pairs_packed if fl.size and int(fl.max()) < (1 << 21) else _pairs_rows)(fl)
    partner[a] = owner[b]
    partner[b] = owner[a]
    return fl, owner, partner


def _anchored(elastic, t_all, n_nodes: int, fl, owner, partner, mat_all, role_arr) -> np.ndarray:
    """The elastic tets (M,) bool in pieces connected to a fixed boundary (bone or the box faces)."""
    keep = elastic.copy()
    fixed_face = keep[owner] & ((partner < 0) | ((partner >= 0) & (role_arr[mat_all[np.maximum(partner, 0)]] == "rigid")))
    M = t_all.shape[0]
    kt = np.nonzero(keep)[0]
    inc = sparse.csr_matrix((np.ones(kt.size * 4), (np.repeat(kt, 4), t_all[kt].ravel())), shape=(M, n_nodes))
    adj = (inc.T @ inc).tocsr()
    ncomp, comp = sparse.csgraph.connected_components(adj, directed=False)
    anchored = np.zeros(ncomp, bool)
    anchored[comp[np.unique(fl[fixed_face].ravel())]] = True
    return keep & anchored[comp[t_all[:, 0]]]


def _surface_sets(keep, new_id, used, p_idx, grid: Grid, fl, owner, partner, mat_all, role: dict,
                  nodes, tets, material):
    """Node sets (box, bone, organ surfaces, prostate) and lumen faces of the kept mesh."""
    kf = keep[owner] & ((partner < 0) | ~keep[np.maximum(partner, 0)])
    beyond = np.where(partner[kf] >= 0, mat_all[np.maximum(partner[kf], 0)].astype(np.int64), -1)
    bf = new_id[fl[kf]]
    sets: dict[str, np.ndarray] = {}
    faces: dict[str, np.ndarray] = {}
    sets["roi_boundary"] = np.unique(bf[beyond < 0])
    rigid_ids = [lid for lid in range(256) if role[lid] == "rigid"]
    sets["bone"] = np.unique(bf[np.isin(beyond, rigid_ids)])
    # organ surfaces (where loads go) only inside the image ROI: an organ cut by the ROI face continues
    # into the box padding as an unloaded tube
    node_roi = np.all((p_idx[used] > -0.5 - 1e-9) & (p_idx[used] < np.asarray(grid.size) - 0.5 + 1e-9), axis=1)
    for organ, lumen in (("bladder", L.BLADDER_LUMEN), ("rectum", L.RECTUM_LUMEN)):
        wall_id = L.BLADDER if organ == "bladder" else L.RECTUM
        sel = (beyond == lumen) & (mat_all[owner[kf]] == wall_id)
        sel &= node_roi[bf].all(axis=1)
        faces[f"{organ}_lumen"] = bf[sel].astype(np.int32)   # normal points into the lumen
        sets[f"{organ}_lumen_side"] = np.unique(bf[sel])
        # outer surface: nodes shared by a wall tet and a kept tet of another label
        on_wall = np.zeros(nodes.shape[0], bool)
        on_wall[tets[material == wall_id].ravel()] = True
        on_other = np.zeros(nodes.shape[0], bool)
        on_other[tets[material != wall_id].ravel()] = True
        sets[f"{organ}_outer"] = np.nonzero(on_wall & on_other & node_roi)[0]
    on_prost = np.zeros(nodes.shape[0], bool)
    on_prost[tets[material == L.PROSTATE].ravel()] = True
    sets["prostate"] = np.nonzero(on_prost)[0]
    return {k: v.astype(np.int32) for k, v in sets.items()}, faces


def build_mesh(labels: np.ndarray, grid: Grid, materials: dict, settings, fine_voxels: float,
               box_margin_mm: float | None = None) -> PelvisMesh:
    """Mesh the elastic part of ``labels`` at interface size ``fine_voxels`` (see module doc)."""
    t0 = time.perf_counter()
    p_idx, t_all, rounds = refine_box(labels, grid, materials, settings, fine_voxels, box_margin_mm)
    t_refine = time.perf_counter() - t0
    p_phys = grid.index_to_physical(p_idx)
    vol = signed_volumes(p_phys, t_all)
    neg = vol < 0
    t_all[neg] = t_all[neg][:, [0, 2, 1, 3]]
    cen = p_idx[t_all].mean(axis=1)
    mat_all = _sample_nearest(labels, cen).astype(np.uint8)
    role = {lid: (materials[lid].role if lid in materials else "elastic") for lid in range(256)}
    role_arr = np.array([role[int(v)] for v in range(256)])
    elastic = role_arr[mat_all] == "elastic"

    fl, owner, partner = _face_partners(t_all)
    n_all = p_idx.shape[0]
    keep = _anchored(elastic, t_all, n_all, fl, owner, partner, mat_all, role_arr)
    dropped = int(elastic.sum() - keep.sum())
    if dropped:
        log.info("dropped %d elastic tets in pieces not anchored to bone or the ROI boundary", dropped)

    # compress nodes
    used = np.zeros(n_all, bool)
    used[t_all[keep].ravel()] = True
    new_id = np.full(n_all, -1, dtype=np.int64)
    new_id[used] = np.arange(used.sum())
    tets = new_id[t_all[keep]].astype(np.int32)
    material = mat_all[keep]
    n_idx = np.asarray(grid.size, float)
    in_roi = np.all((cen[keep] > -0.5) & (cen[keep] < n_idx - 0.5), axis=1)
    nodes = p_phys[used]
    sets, faces = _surface_sets(keep, new_id, used, p_idx, grid, fl, owner, partner, mat_all, role,
                                nodes, tets, material)

    info = {"fine_voxels": float(fine_voxels), "coarse_voxels": int(settings.coarse_voxels),
            "refine_rounds": rounds, "n_nodes": int(nodes.shape[0]), "n_tets": int(tets.shape[0]),
            "n_tets_box": int(t_all.shape[0]), "dropped_unanchored_tets": dropped,
            "box_margin_mm": box_margin(settings, box_margin_mm),
            "box_mm": [p_phys.min(axis=0).tolist(), p_phys.max(axis=0).tolist()],
            "h_fine_mm": float(fine_voxels * min(grid.spacing)),
            "tets_per_label": {L.PELVIS_LABELS.get(int(k), str(k)): int((material == k).sum())
                               for k in np.unique(material)},
            "time_s": time.perf_counter() - t0, "refine_time_s": t_refine}
    log.info("mesh fine=%.3g vox: %d nodes, %d tets (%.2f s)", fine_voxels, nodes.shape[0], tets.shape[0],
             info["time_s"])
    return PelvisMesh(nodes=nodes, tets=tets, material=material, fine_voxels=float(fine_voxels),
                      sets=sets, faces=faces, info=info, in_roi=in_roi)


def mesh_label_dice(mesh: PelvisMesh, labels: np.ndarray, grid: Grid, tet_index: np.ndarray | None = None) -> dict:
    """Per-label Dice of the mesh material (rasterised at voxel centres) against the voxel labels.

    Voxels outside the mesh count as "not this label" for the mesh side.
    """
    if tet_index is None:
        from .raster import locate_voxels
        tet_index, _ = locate_voxels(mesh.nodes, mesh.tets, grid)
    inside = tet_index >= 0
    mvol = np.full(labels.shape, 255, dtype=np.int16)
    mvol[inside] = mesh.material[tet_index[inside]]
    out = {}
    for lid in np.unique(mesh.material):
        a = mvol == lid
        b = labels == lid
        den = int(a.sum() + b.sum())
        out[L.PELVIS_LABELS.get(int(lid), str(int(lid)))] = float(2.0 * (a & b).sum() / den) if den else None
    return out
