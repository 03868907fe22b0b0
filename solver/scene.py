"""Scene: everything needed to build one case, bit for bit (DESIGN.md "Data flow").

One module on purpose: the scene's pydantic models are one schema, and every default lives here.

A scene is a pydantic model loadable from YAML or JSON. Every default lives in this
module and nowhere else; the resolved scene (``scene.model_dump(mode="json")``) is
what a bundle records in its ``scene`` attribute, so ``Scene.model_validate(recorded)``
rebuilds the same case.

Coordinates are LPS mm: +x patient left, +y posterior, +z superior.

Material defaults
-----------------
One table, ``solver.labels.TISSUES``, gives every label its role, E, nu, CT number and
texture, with sources: prostate 40 kPa / 0.4 and pelvic tissue 1 kPa / 0.35 from Lee, Lin &
Foskey (MICCAI 2008); fat compartments and (by default) muscles take the paper's tissue value;
walls and the rectoprostatic fascia 10 kPa / 0.4 (engineering defaults); bone rigid; lumens
hollow. ``default_materials``, ``default_hu`` and ``default_texture_gain`` read it.

Load sign conventions
---------------------
- ``surface``: ``bladder_change_mm`` > 0 raises the bladder dome (filling), < 0 lowers it
  (voiding); ``bladder_base_descent_mm`` > 0 lowers the bladder base onto the prostate;
  ``rectum_distension_mm`` > 0 grows the rectal diameter (the anterior wall moves anteriorly by
  that much, the posterior wall stays on the sacrum). One smooth field, see
  ``solver.loads.parametric_displacement``.
- ``pressure``: ``bladder_pressure_kPa`` is the lumen pressure acting on the inner wall.
  > 0 inflates the bladder, < 0 pulls the wall inward (the paper's experiment 2 applies
  "a constant inward pressure", hence the negative default).
- ``scale`` multiplies every load (stability ladder).

The default change (dome +2.5 mm, base -2.5 mm, rectal diameter +3.5 mm) keeps the volume
p99 principal strain of experiment 1 below the 15 % where linear elasticity stops being
honest (measured 0.13-0.14 on the three pelvis-quick seeds) while the prostate moves about
1.6-1.8 mm on average; the ladder (x2, x4) goes past the limit and the stats say so. The
strain is set by the organs' own change (hoop strain of the rectum ~ distension / diameter,
bladder ~ (rise + descent) / height), so the ROI leaves >= 40 mm of tissue above the dome.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from . import labels as L
from .grid import Grid

log = logging.getLogger(__name__)

SCENE_VERSION = 3  # 2: smooth parametric surface load, taller default ROI; 3: anatomy v2 (tissue table, fillings, match load, ramp noise)

Vec3 = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class SceneError(ValueError):
    """A scene file could not be read or is invalid; the message names the file and the fields."""


# --------------------------------------------------------------------------- grid
# Default region of interest of the synthetic pelvis: a 192 x 144 x 176 mm box centred
# at ROI_CENTER_MM (the prostate centre is the body-frame origin): z from -58 to +114 mm,
# >= 40 mm of tissue above the bladder dome (whose top is near z = 75) before the fixed boundary.
ROI_CENTER_MM: Vec3 = (0.0, 6.0, 28.0)


class GridSpec(_Model):
    size: tuple[int, int, int] = (48, 36, 44)  # (X, Y, Z) voxels
    spacing: Vec3 = (4.0, 4.0, 4.0)
    origin: Vec3 | None = None  # None: centre the grid on ROI_CENTER_MM
    direction: tuple[float, float, float, float, float, float, float, float, float] = (
        1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)

    @field_validator("size")
    @classmethod
    def _size(cls, v):
        if min(v) < 4:
            raise ValueError(f"grid size must be >= 4 voxels per axis, got {v}")
        return v

    @field_validator("spacing")
    @classmethod
    def _spacing(cls, v):
        if min(v) <= 0:
            raise ValueError(f"grid spacing must be > 0 mm, got {v}")
        return v

    @model_validator(mode="after")
    def _resolve(self):
        d = np.asarray(self.direction, float).reshape(3, 3)
        if not np.allclose(d.T @ d, np.eye(3), atol=1e-6):
            raise ValueError(f"grid direction must be an orthonormal 3x3 matrix, got {self.direction}")
        if self.origin is None:
            half = d @ ((np.asarray(self.size, float) - 1.0) * np.asarray(self.spacing) / 2.0)
            object.__setattr__(self, "origin", tuple(float(v) for v in np.asarray(ROI_CENTER_MM) - half))
        return self

    def to_grid(self) -> Grid:
        """This spec as a solver Grid."""
        return Grid(size=self.size, spacing=self.spacing, origin=self.origin, direction=self.direction)

    @classmethod
    def from_grid(cls, g: Grid) -> "GridSpec":
        """A GridSpec from a solver Grid."""
        return cls(size=g.size, spacing=g.spacing, origin=g.origin, direction=g.direction)


# ------------------------------------------------------------------------ anatomy
class ShapeParams(_Model):
    """Nominal synthetic pelvis in mm (body frame: prostate centre at 0). See solver/anatomy.py."""
    prostate_semi_axes: Vec3 = (20.0, 15.0, 17.5)      # 40 x 30 x 35 mm (LR x AP x SI)
    bladder_semi_axes: Vec3 = (34.0, 28.0, 26.0)       # outer surface, moderately filled (~100 mL)
    bladder_wall_mm: float = Field(4.0, ge=1.0, le=10.0)
    bladder_gap_mm: float = Field(5.0, ge=0.0)         # soft tissue between prostate base and bladder
    rectum_radius_mm: float = Field(16.0, gt=4.0)      # outer radius
    rectum_wall_mm: float = Field(4.0, ge=1.0, le=10.0)
    rectum_gap_mm: float = Field(5.0, ge=0.0)          # Denonvilliers fascia / tissue behind the prostate
    gas_fraction: float = Field(0.35, ge=0.0, le=1.0)  # of the lumen radius, anterior (up when supine)
    fat_fraction: float = Field(0.3, ge=0.0, le=0.9)   # of the free tissue, as smooth blobs
    variation: float = Field(0.12, ge=0.0, le=0.4)     # relative per-seed jitter of sizes / positions


_Lean = Annotated[float, Field(ge=-25.0, le=25.0)]   # mm
_Aspect = Annotated[float, Field(ge=0.5, le=2.0)]


class Filling(_Model):
    """Bladder and rectum filling on one day (solver/anatomy/organs.py); the rest of the patient is fixed.

    ``rectum_distension_mm`` grows the rectal radius over a smooth bump centred
    ``rectum_distension_center_mm`` above the prostate centre (the posterior wall stays on the
    mesorectal fat, so the anterior wall moves anteriorly by twice the radius change).

    The day's shape (all zero or one on day 1, drawn on day 2 by ``solver.load_draws.draw_day2_load``):
    a bladder does not fill as a scaled copy of itself. Bowel loops and the sigmoid press on its dome,
    so it leans (``bladder_lean_mm``: LR, AP shift of the dome over its neck, which stays) and
    changes aspect (``bladder_aspect``: LR, AP, SI factors on the patient's own; the volume is
    kept). A distended rectum bulges to one side (``rectum_lateral_mm``: LR shift of its centreline
    over the distension bump), and gas collects in a shorter pocket elsewhere along it
    (``rectum_pocket_mm`` of radius change, negative where the lumen has emptied).
    """
    bladder_volume_ml: float = Field(150.0, ge=20.0, le=700.0)
    rectum_distension_mm: float = Field(0.0, ge=-5.0, le=15.0)
    rectum_distension_center_mm: float = Field(5.0, ge=-40.0, le=80.0)
    rectum_distension_length_mm: float = Field(60.0, gt=10.0, le=200.0)
    rectum_gas: float = Field(0.2, ge=0.0, le=1.0)     # mean fraction of the lumen holding gas
    content_seed: int = Field(0, ge=0)                 # pattern of gas and stool along the rectum
    bladder_lean_mm: tuple[_Lean, _Lean] = (0.0, 0.0)  # LR (x), AP (y; -y is anterior) shift of the dome over the neck
    bladder_aspect: tuple[_Aspect, _Aspect, _Aspect] = (1.0, 1.0, 1.0)  # LR, AP, SI factors on the patient's aspect
    rectum_lateral_mm: float = Field(0.0, ge=-15.0, le=15.0)
    rectum_pocket_mm: float = Field(0.0, ge=-5.0, le=10.0)
    rectum_pocket_center_mm: float = Field(30.0, ge=-40.0, le=80.0)
    rectum_pocket_length_mm: float = Field(20.0, gt=5.0, le=100.0)


class SyntheticAnatomy(_Model):
    kind: Literal["synthetic"] = "synthetic"
    seed: int = Field(0, ge=0)
    shape: ShapeParams = ShapeParams()
    filling: Filling = Filling()


class ImportedAnatomy(_Model):
    """A label map plus a CT image (NIfTI or MHA), both on one grid.

    ``label_names`` maps the file's label ids to names; ``roles`` says which of those
    names are the prostate, bladder wall, ... Unlisted nonzero labels are soft tissue;
    label 0 becomes ``background_role``.
    """
    kind: Literal["imported"] = "imported"
    labels_path: str
    image_path: str | None = None   # None: a CT-like image is synthesised on the labels (scene.image)
    label_names: dict[int, str]
    roles: dict[str, list[str]] = Field(default_factory=lambda: {
        name: [name] for name in L.PELVIS_LABELS.values() if name != "outside"})
    background_role: Literal["soft_tissue", "outside"] = "soft_tissue"

    @model_validator(mode="after")
    def _check_roles(self):
        allowed = set(L.PELVIS_LABELS.values()) - {"outside"}
        bad = sorted(set(self.roles) - allowed)
        if bad:
            raise ValueError(f"unknown role(s) {bad}; roles are {sorted(allowed)}")
        names = set(self.label_names.values())
        for role, ns in self.roles.items():
            missing = [n for n in ns if n not in names]
            if missing and role in ("prostate", "bladder", "rectum"):
                raise ValueError(f"role {role!r} names {missing}, which are not in label_names {sorted(names)}")
        if not any(n in names for n in self.roles.get("prostate", [])):
            raise ValueError("an imported anatomy needs a prostate label (roles['prostate'])")
        return self


Anatomy = Annotated[Union[SyntheticAnatomy, ImportedAnatomy], Field(discriminator="kind")]


# ---------------------------------------------------------------------- materials
class Material(_Model):
    name: str
    E_kPa: float = Field(gt=0.0)
    nu: float = Field(ge=0.0, lt=0.5)
    role: Literal["elastic", "rigid", "lumen", "outside"] = "elastic"


def default_materials() -> dict[int, Material]:
    """Per-label materials from the tissue table ``solver.labels.TISSUES`` (sources there)."""
    return {lid: Material(name=t.name, E_kPa=t.E_kPa, nu=t.nu, role=t.role) for lid, t in L.TISSUES.items()}


# -------------------------------------------------------------------------- loads
class RectalSegment(_Model):
    """A stretch of the rectum whose diameter changes (gas or stool arriving, > 0, or leaving, < 0).

    Full change over ``length_mm`` centred ``center_mm`` above the prostate's mid-height (z),
    fading to 0 over ``SurfaceLoad.rectum_taper_mm`` on either side.
    """
    center_mm: float = 0.0
    length_mm: float = Field(35.0, ge=0.0)
    distension_mm: float = 3.5


class SurfaceLoad(_Model):
    """Experiment 1: Dirichlet displacement on the bladder and rectum surfaces.

    Either parametric (normal offsets in mm) or from a target label map on the same
    grid (``target_labels_path``, canonical pelvis ids), matched by closest point.
    """
    kind: Literal["surface"] = "surface"
    bladder_change_mm: float = 2.5
    rectum_distension_mm: float = 3.5
    target_labels_path: str | None = None
    # parametric shape of the change (solver.loads.parametric_displacement)
    bladder_lateral_fraction: float = Field(0.35, ge=0.0, le=1.0)   # lateral / superior growth rate
    bladder_anterior_fraction: float = Field(0.35, ge=0.0, le=1.0)  # anterior / superior growth rate
    bladder_decay_mm: float = Field(15.0, gt=0.0)     # decay of the bladder field outside the bladder
    bladder_base_descent_mm: float = 2.5               # the filling bladder's base descends onto the prostate
    bladder_neck_free_mm: float = Field(0.0, ge=0.0)  # bladder nodes this close to the prostate stay free
    rectum_taper_mm: float = Field(35.0, gt=0.0)      # distension fades over this length along z
    # > 0: the bladder grows more to the patient's left (+x) than to the right, by factors 1 +- a
    bladder_lateral_asymmetry: float = Field(0.0, ge=-0.9, le=0.9)
    # the growth axis tilted from +z about x (toward posterior for > 0) then about y, degrees
    bladder_tilt_deg: tuple[float, float] = (0.0, 0.0)
    bladder_shift_mm: Vec3 = (0.0, 0.0, 0.0)   # translation of the whole bladder (decays outside as the rest)
    # empty: one distension of rectum_distension_mm over the prostate's height; else these
    # segments (their own amplitudes, rectum_distension_mm unused) along the rectum
    rectum_segments: list[RectalSegment] = Field(default_factory=list)
    scale: float = Field(1.0, ge=0.0)


class PressureLoad(_Model):
    """Experiment 2: a bladder lumen pressure (kPa); > 0 inflates, < 0 is inward.

    ``gradient_per_mm`` g (1/mm, LPS) makes it non-uniform: a lumen face at centroid c takes
    p (1 + g . (c - c_lumen)), c_lumen the mean of the lumen face centroids (0: constant, as in the paper).
    """
    kind: Literal["pressure"] = "pressure"
    bladder_pressure_kPa: float = -0.45
    gradient_per_mm: Vec3 = (0.0, 0.0, 0.0)
    scale: float = Field(1.0, ge=0.0)


class MatchLoad(_Model):
    """Experiment 1 as the paper's section 3.1: bladder and rectum surfaces matched (closest point)
    to a day-2 anatomy drawn by the anatomy generator itself at the filling ``day2``
    (solver.anatomy.day2_anatomy; synthetic anatomies only)."""
    kind: Literal["match"] = "match"
    day2: Filling = Filling(bladder_volume_ml=190.0, rectum_distension_mm=8.0)
    # bladder nodes this close to the prostate stay free: the bladder neck slides with the prostate
    # base, a tangential motion closest-point matching cannot see (it would pin the neck)
    bladder_neck_free_mm: float = Field(10.0, ge=0.0)
    # Gaussian smoothing of the matched offsets over each organ's surface nodes (0: raw closest points)
    smooth_mm: float = Field(4.0, ge=0.0)
    scale: float = Field(1.0, ge=0.0)


Load = Annotated[Union[SurfaceLoad, PressureLoad, MatchLoad], Field(discriminator="kind")]


# ------------------------------------------------------------------ mesh / image
class MeshSettings(_Model):
    """Structured Kuhn tets refined by longest-edge bisection (solver/mesh.py).

    Sizes are in voxels of the scene grid (cube edge of the Kuhn cells).
    ``levels`` are the candidate fine sizes at organ interfaces, coarsest first; the
    builder picks the coarsest whose estimated discretization error is within tolerance.
    """
    coarse_voxels: int = Field(4, ge=1)
    levels: list[float] = Field(default_factory=lambda: [1.0, 0.5])
    band: float = Field(0.5, ge=0.0)            # refine within (sqrt(3)/2 + band) * h of an interface
    bone_factor: float = Field(2.0, ge=1.0)     # bone interfaces: bone_factor * fine above a voxel, fine below
    prostate_margin_mm: float = Field(8.0, ge=0.0)  # fine inside and around the prostate
    # levels < 1 voxel refine only this close to the prostate; None: like any level (all interfaces)
    subvoxel_margin_mm: float | None = Field(4.0, ge=0.0)
    select_level: bool = True                   # False: use levels[0] and skip the estimate
    min_organ_dice: float = Field(0.95, ge=0.0, le=1.0)  # a shipped level resolves prostate, bladder, rectum
    # mechanical box: the image ROI grown by this on every side (unrefined cells, nearest ROI label), faces
    # fixed. 64 mm of uniform 16 mm cells let 32 mm more move a region mean by 0.17 mm (pelvis-quick c00);
    # 320 mm of cells growing 1.5x outward (6 per side): 32 mm more moves a region mean by <= 0.0022 mm
    # (pelvis-quick c00 exp1 0.0016 mm in fat, exp2 0.0022 mm in rectus abdominis; 4 mm level, 173k DOF)
    box_margin_mm: float = Field(320.0, ge=0.0)
    # padding cell widths grow by this factor outward from the ROI (1: uniform coarse cells)
    box_grading: float = Field(1.5, ge=1.0)

    @field_validator("coarse_voxels")
    @classmethod
    def _pow2(cls, v):
        if v & (v - 1):
            raise ValueError(f"coarse_voxels must be a power of two, got {v}")
        return v

    @field_validator("levels")
    @classmethod
    def _levels(cls, v):
        if not v:
            raise ValueError("mesh.levels needs at least one fine size")
        for h in v:
            e = np.log2(h)
            if h <= 0 or abs(e - round(e)) > 1e-9:
                raise ValueError(f"mesh.levels must be powers of two (voxels), got {h}")
        if list(v) != sorted(v, reverse=True):
            raise ValueError(f"mesh.levels must go from coarse to fine, got {v}")
        return v


def default_hu() -> dict[int, float]:
    """CT numbers per canonical label (HU) from ``solver.labels.TISSUES``."""
    return {lid: t.hu for lid, t in L.TISSUES.items()}


def default_texture_gain() -> dict[int, float]:
    """Texture gain per canonical label from ``solver.labels.TISSUES`` (labels with gain 1 left out)."""
    return {lid: t.texture_gain for lid, t in L.TISSUES.items() if t.texture_gain != 1.0}


class ImageSettings(_Model):
    hu: dict[int, float] = Field(default_factory=default_hu)       # per label; rectal contents = rectum_lumen
    gas_hu: float = -800.0                                          # rectal gas
    cortex_hu: float = 1200.0                                       # cortical rim of bone
    cortex_mm: float = Field(2.0, ge=0.0)
    trabecular_hu: float = Field(120.0, ge=0.0)   # amplitude of the marrow / trabecular pattern in bone
    texture_hu: float = Field(12.0, ge=0.0)        # smooth tissue texture that moves with the tissue
    texture_corr_mm: float = Field(3.0, ge=0.0)
    texture_gain: dict[int, float] = Field(default_factory=default_texture_gain)  # per label, 1 if absent
    noise_hu: float = Field(8.0, ge=0.0)           # acquisition noise, independent per image
    noise_corr_mm: float = Field(0.0, ge=0.0)     # > 0: Gaussian-correlated noise (overrides noise_nps)
    # "ramp": filtered-backprojection noise, in-plane NPS ~ |f| x Hann window (solver.imaging.ct_noise)
    noise_nps: Literal["ramp", "white"] = "ramp"
    noise_cutoff: float = Field(1.0, gt=0.0, le=1.0)  # Hann window cutoff, fraction of the in-plane Nyquist


# -------------------------------------------------------------------------- scene
class Scene(_Model):
    scene_version: int = SCENE_VERSION
    name: str = "pelvis"
    case_id: str = Field(min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    suite: str = Field("custom", min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    split: Literal["train", "test"] = "train"
    visibility: Literal["public", "hidden"] = "public"
    tags: dict[str, str | float | int] = Field(default_factory=dict)
    anatomy: Anatomy = SyntheticAnatomy()
    grid: GridSpec = GridSpec()
    materials: dict[int, Material] = Field(default_factory=default_materials)
    load: Load = SurfaceLoad()
    mesh: MeshSettings = MeshSettings()
    solver: dict = Field(default_factory=dict)  # fem.SolverSettings fields, resolved on validation
    image: ImageSettings = ImageSettings()
    seed: int = Field(0, ge=0)                  # acquisition noise
    discretization_tol_mm: float = Field(0.05, gt=0.0)

    @field_validator("materials")
    @classmethod
    def _materials(cls, v):
        for lid in v:
            if not 0 <= int(lid) <= 255:
                raise ValueError(f"material label ids must be 0..255, got {lid}")
        if not any(m.role == "elastic" for m in v.values()):
            raise ValueError("the material table needs at least one elastic material")
        return v

    @field_validator("solver", mode="before")
    @classmethod
    def _solver(cls, v):
        from .fem import SolverSettings

        s = v if isinstance(v, SolverSettings) else SolverSettings.model_validate(v or {})
        return s.model_dump(mode="json")

    def solver_settings(self):
        """The scene's ``solver`` section as a ``solver.fem.SolverSettings``."""
        from .fem import SolverSettings
        return SolverSettings.model_validate(self.solver)

    def resolved(self) -> dict:
        """The full scene with every default filled in (what the bundle records)."""
        return self.model_dump(mode="json")

    # -- files ------------------------------------------------------------
    @classmethod
    def from_file(cls, path: str | Path) -> "Scene":
        """Read a YAML or JSON scene file (``scene.load`` is the load field, so the reader has its own name)."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise SceneError(f"cannot read scene file {path}: {exc}") from exc
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                import yaml
                data = yaml.safe_load(text)
        except Exception as exc:  # yaml.YAMLError, json.JSONDecodeError
            raise SceneError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'}: {exc}") from exc
        if not isinstance(data, dict):
            raise SceneError(f"{path}: a scene must be a mapping, got {type(data).__name__}")
        try:
            scene = cls.model_validate(data)
        except ValidationError as exc:
            raise SceneError(f"{path}: invalid scene:\n{format_errors(exc)}") from exc
        # relative paths in imported anatomies are relative to the scene file
        if isinstance(scene.anatomy, ImportedAnatomy):
            a = scene.anatomy
            upd = {k: str((path.parent / getattr(a, k)).resolve()) for k in ("labels_path", "image_path")
                   if getattr(a, k) is not None and not Path(getattr(a, k)).is_absolute()}
            if upd:
                scene = scene.model_copy(update={"anatomy": a.model_copy(update=upd)})
        if isinstance(scene.load, SurfaceLoad) and scene.load.target_labels_path \
                and not Path(scene.load.target_labels_path).is_absolute():
            p = str((path.parent / scene.load.target_labels_path).resolve())
            scene = scene.model_copy(update={"load": scene.load.model_copy(update={"target_labels_path": p})})
        return scene

    def save(self, path: str | Path) -> Path:
        """Write the resolved scene to ``path`` (JSON if the suffix is .json, else YAML) and return the path."""
        path = Path(path)
        data = self.resolved()
        if path.suffix.lower() == ".json":
            path.write_text(json.dumps(data, indent=2, sort_keys=True))
        else:
            import yaml
            path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path


def format_errors(exc: ValidationError) -> str:
    """One line per error: dotted field path, message, and the offending value."""
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(scene)"
        val = e.get("input")
        sval = repr(val)
        if len(sval) > 60:
            sval = sval[:57] + "..."
        lines.append(f"  {loc}: {e['msg']} (got {sval})")
    return "\n".join(lines)

