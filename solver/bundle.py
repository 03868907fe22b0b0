"""Case bundle (HDF5): the contract between solver and service (DESIGN.md).

One file per case. Volumes are stored as (Z, Y, X[, 3]) arrays on one shared grid.
The reader opens lazily: only the datasets asked for are read.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .grid import Grid

# 2: stats carry truth_uncertainty_mm per region, box_sensitivity, discretization_estimate_kind
# 3: a neo-Hookean pressure load is its mean over the lumen faces as a follower load plus the drawn variation
#    as a dead load on the reference faces (stats.pressure_load says so); stats gain loads.face_pressure_kPa,
#    loads.released_nodes and model_criteria.strain_volume
# 4: the scene's day-2 Filling gains its shape (bladder_lean_mm, bladder_aspect, rectum_lateral_mm, rectum_pocket_*;
#    a reader of 3 refuses such scenes), stats.independence gains shipped_draw and draw_max_correlations
# 5: stats.discretization.contraction.F is a table per region (was one float); stats.independence gains
#    draw_prostate_mean_mm (experiment 1's draws are kept only when the prostate moves 5 to 12 mm)
# 6: stats.discretization.contraction gains voxel_mm (the table is the one fitted at the voxel size nearest
#    the case's: pelvis-v1 has its own) and its calibration is that table's record alone
FORMAT_VERSION = 6

PUBLIC_DATASETS = ("reference/image", "reference/labels", "deformed/image")
TRUTH_DATASETS = ("deformed/labels", "truth/forward", "truth/inverse", "truth/valid")
SECRET_ATTR = "suite_secret"


class BundleError(ValueError):
    """A bundle is missing, malformed, or of an unsupported format version."""


@dataclass
class CaseBundle:
    case_id: str
    suite: str
    grid: Grid
    labels_table: dict[int, str]
    reference_image: np.ndarray
    reference_labels: np.ndarray
    deformed_image: np.ndarray
    deformed_labels: np.ndarray
    forward: np.ndarray   # u on the reference grid, (Z,Y,X,3)
    inverse: np.ndarray   # w on the deformed grid, (Z,Y,X,3)
    valid: np.ndarray     # bool (Z,Y,X) on the reference grid
    scene: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    solver_version: str = ""
    mesh_nodes: np.ndarray | None = None
    mesh_tets: np.ndarray | None = None
    mesh_material: np.ndarray | None = None
    mesh_displacement: np.ndarray | None = None
    mesh_constrained: np.ndarray | None = None
    mesh_loaded: np.ndarray | None = None
    material_table: dict = field(default_factory=dict)  # {id: {"name", "E_kPa", "nu"}}
    mesh_model: str = "linear"  # mesh/displacement attr model: "linear" | "neo-hookean"
    # hidden suites only: the secret their seeds were derived from (solver.suites); root attr
    # SECRET_ATTR, read back only to rebuild the suite; never served, exported or logged
    suite_secret: str | None = field(default=None, repr=False)

    def validate(self) -> None:
        """Raise BundleError unless arrays are (Z, Y, X) or (Z, Y, X, 3), tets (M, 4)/(M, 10), the P1 field unfolded."""
        s = self.grid.shape
        checks = {
            "reference/image": (self.reference_image, s), "reference/labels": (self.reference_labels, s),
            "deformed/image": (self.deformed_image, s), "deformed/labels": (self.deformed_labels, s),
            "truth/forward": (self.forward, s + (3,)), "truth/inverse": (self.inverse, s + (3,)),
            "truth/valid": (self.valid, s),
        }
        for name, (arr, shape) in checks.items():
            if arr is None or tuple(arr.shape) != shape:
                raise BundleError(f"{name} has shape {None if arr is None else arr.shape}, expected {shape}")
        if self.mesh_tets is not None and self.mesh_tets.ndim == 2 and self.mesh_tets.shape[1] not in (4, 10):
            raise BundleError("mesh/tets must be (M, 4) for P1 or (M, 10) for P2")
        if self.mesh_displacement is not None and self.mesh_tets is not None and self.mesh_tets.shape[1] == 4:
            from .hyperelastic import require_unfolded  # a folded field is never written as truth
            from .p1 import signed_volumes
            # elements of zero reference volume (placeholder meshes of synthetic test cases) carry no field
            tets = self.mesh_tets[signed_volumes(self.mesh_nodes, self.mesh_tets) != 0]
            if len(tets):
                require_unfolded(self.mesh_nodes, tets, self.mesh_displacement, "mesh/displacement")
        if self.mesh_model not in ("linear", "neo-hookean"):
            raise BundleError(f"mesh/displacement model must be 'linear' or 'neo-hookean', got {self.mesh_model!r}")


def write_bundle(path: str | os.PathLike, case: CaseBundle) -> Path:
    """Write atomically (temp file in the same folder, then rename)."""
    case.validate()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".h5.tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["case_id"] = case.case_id
            f.attrs["suite"] = case.suite
            f.attrs["scene"] = json.dumps(case.scene, sort_keys=True)
            f.attrs["solver_version"] = case.solver_version
            f.attrs["stats"] = json.dumps(_jsonable(case.stats), sort_keys=True)
            if case.suite_secret:
                f.attrs[SECRET_ATTR] = case.suite_secret
            g = f.create_group("grid")
            g.attrs["origin"] = np.asarray(case.grid.origin, dtype=np.float64)
            g.attrs["spacing"] = np.asarray(case.grid.spacing, dtype=np.float64)
            g.attrs["direction"] = np.asarray(case.grid.direction, dtype=np.float64)
            g.attrs["size"] = np.asarray(case.grid.size, dtype=np.int64)
            comp = dict(compression="gzip", compression_opts=4, shuffle=True)
            vol_chunks = _chunks(case.grid.shape)
            ref = f.create_group("reference")
            ref.create_dataset("image", data=case.reference_image.astype(np.float32), chunks=vol_chunks, **comp)
            ds = ref.create_dataset("labels", data=case.reference_labels.astype(np.uint8), chunks=vol_chunks, **comp)
            ds.attrs["labels"] = json.dumps({str(k): v for k, v in sorted(case.labels_table.items())})
            dfm = f.create_group("deformed")
            dfm.create_dataset("image", data=case.deformed_image.astype(np.float32), chunks=vol_chunks, **comp)
            dfm.create_dataset("labels", data=case.deformed_labels.astype(np.uint8), chunks=vol_chunks, **comp)
            tr = f.create_group("truth")
            vchunks = vol_chunks + (3,)
            tr.create_dataset("forward", data=case.forward.astype(np.float32), chunks=vchunks, **comp)
            tr.create_dataset("inverse", data=case.inverse.astype(np.float32), chunks=vchunks, **comp)
            tr.create_dataset("valid", data=case.valid.astype(bool), chunks=vol_chunks, **comp)
            if case.mesh_nodes is not None:
                m = f.create_group("mesh")
                m.create_dataset("nodes", data=np.asarray(case.mesh_nodes, dtype=np.float64), **comp)
                m.create_dataset("tets", data=np.asarray(case.mesh_tets, dtype=np.int32), **comp)
                mat = m.create_dataset("material", data=np.asarray(case.mesh_material, dtype=np.uint8), **comp)
                mat.attrs["table"] = json.dumps({str(k): v for k, v in case.material_table.items()})
                ds = m.create_dataset("displacement", data=np.asarray(case.mesh_displacement, dtype=np.float64), **comp)
                ds.attrs["model"] = case.mesh_model
                m.create_dataset("constrained", data=np.asarray(
                    case.mesh_constrained if case.mesh_constrained is not None else [], dtype=np.int32))
                m.create_dataset("loaded", data=np.asarray(
                    case.mesh_loaded if case.mesh_loaded is not None else [], dtype=np.int32))
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; bundles are shared read-only data
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _chunks(shape):
    return tuple(min(s, c) for s, c in zip(shape, (16, 64, 64)))


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


class BundleReader:
    """Lazy read access to one bundle: ``with BundleReader(p) as b: b.array("truth/forward")``."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, FileNotFoundError) as exc:
            raise BundleError(f"cannot open case bundle {self.path.name}: {exc}") from exc
        version = int(self._f.attrs.get("format_version", -1))
        if version != FORMAT_VERSION:
            self._f.close()
            raise BundleError(f"{self.path.name}: format_version {version}, this code reads {FORMAT_VERSION}"
                              + ("; rebuild it (physreg build-suite NAME --force)" if 0 < version < FORMAT_VERSION else ""))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """Close the underlying HDF5 file."""
        self._f.close()

    @property
    def case_id(self) -> str:
        """The case id stored in the file's attributes."""
        return str(self._f.attrs["case_id"])

    @property
    def suite(self) -> str:
        """The name of the suite the case belongs to."""
        return str(self._f.attrs["suite"])

    @property
    def solver_version(self) -> str:
        """The solver version that wrote the case (empty string if not recorded)."""
        return str(self._f.attrs.get("solver_version", ""))

    @property
    def scene(self) -> dict:
        """The resolved scene (dict) the case was simulated from."""
        return json.loads(self._f.attrs["scene"])

    @property
    def stats(self) -> dict:
        """The simulation statistics recorded with the case (dict)."""
        return json.loads(self._f.attrs["stats"])

    @property
    def grid(self) -> Grid:
        """The case's image Grid (size, spacing in mm, origin in mm, direction)."""
        g = self._f["grid"].attrs
        return Grid(size=tuple(g["size"]), spacing=tuple(g["spacing"]), origin=tuple(g["origin"]),
                    direction=tuple(g["direction"]))

    @property
    def labels_table(self) -> dict[int, str]:
        """Label id -> tissue name of the reference label map."""
        return {int(k): v for k, v in json.loads(self._f["reference/labels"].attrs["labels"]).items()}

    @property
    def material_table(self) -> dict:
        """The mesh material table (dict), empty if the case has no mesh."""
        if "mesh/material" not in self._f:
            return {}
        return json.loads(self._f["mesh/material"].attrs["table"])

    def has(self, name: str) -> bool:
        """Whether the file holds a dataset at ``name`` (e.g. ``"mesh/nodes"``)."""
        return name in self._f

    def array(self, name: str) -> np.ndarray:
        """The dataset ``name`` read as a numpy array; BundleError if it is absent."""
        if name not in self._f:
            raise BundleError(f"{self.path.name} has no dataset {name}")
        return self._f[name][()]

    def load(self) -> CaseBundle:
        """Read the whole case into a CaseBundle (images, labels, truth fields in mm, mesh if present)."""
        a = self.array
        mesh = self.has("mesh/nodes")
        return CaseBundle(
            case_id=self.case_id, suite=self.suite, grid=self.grid, labels_table=self.labels_table,
            reference_image=a("reference/image"), reference_labels=a("reference/labels"),
            deformed_image=a("deformed/image"), deformed_labels=a("deformed/labels"),
            forward=a("truth/forward"), inverse=a("truth/inverse"), valid=a("truth/valid"),
            scene=self.scene, stats=self.stats, solver_version=self.solver_version,
            mesh_nodes=a("mesh/nodes") if mesh else None, mesh_tets=a("mesh/tets") if mesh else None,
            mesh_material=a("mesh/material") if mesh else None,
            mesh_displacement=a("mesh/displacement") if mesh else None,
            mesh_constrained=a("mesh/constrained") if mesh else None,
            mesh_loaded=a("mesh/loaded") if mesh else None, material_table=self.material_table,
            mesh_model=str(self._f["mesh/displacement"].attrs.get("model", "linear")) if mesh else "linear",
            suite_secret=_attr_str(self._f.attrs.get(SECRET_ATTR)),
        )


def read_suite_secret(path: str | os.PathLike) -> str | None:
    """The hidden-suite secret stored in a bundle (any format version), or None."""
    try:
        with h5py.File(path, "r") as f:
            return _attr_str(f.attrs.get(SECRET_ATTR))
    except OSError:
        return None


def _attr_str(v) -> str | None:
    if v is None:
        return None
    return v.decode() if isinstance(v, bytes) else str(v)


def read_bundle(path: str | os.PathLike) -> CaseBundle:
    """Read the case bundle at ``path`` into a CaseBundle."""
    with BundleReader(path) as r:
        return r.load()


def export_public_nifti(path: str | os.PathLike, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write reference.nii.gz, deformed.nii.gz and reference_labels.nii.gz with the case geometry."""
    import SimpleITK as sitk

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    with BundleReader(path) as b:
        grid = b.grid
        for name, ds, dtype in (("reference.nii.gz", "reference/image", np.float32),
                                ("deformed.nii.gz", "deformed/image", np.float32),
                                ("reference_labels.nii.gz", "reference/labels", np.uint8)):
            target = out_dir / name
            tmp = target.with_name("." + name + ".tmp.nii.gz")
            sitk.WriteImage(grid.to_sitk(b.array(ds).astype(dtype)), str(tmp), useCompression=True)
            os.replace(tmp, target)
            written[name] = target
    return written
