"""Imported anatomies: a label map (NIfTI/MHA via SimpleITK), optionally with its CT image.

Label names are mapped to the canonical pelvis ids of ``solver.labels`` by role. Without a CT
image (``image_path`` None) a CT-like image is synthesised on the labels (solver.anatomy.ct), as
the paper built its phantom on segmented CT; grids with any direction (reversed axes) and
anisotropic spacing are taken as SimpleITK reports them.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import labels as L
from ..grid import Grid

log = logging.getLogger(__name__)


def map_labels(raw: np.ndarray, anatomy) -> np.ndarray:
    """File label ids -> canonical ids by name and role (unlisted nonzero labels: soft tissue)."""
    name_to_id = {v: k for k, v in L.PELVIS_LABELS.items()}
    role_of_name = {n: role for role, names in anatomy.roles.items() for n in names}
    lut = {0: name_to_id[anatomy.background_role]}
    for lid in np.unique(raw):
        if lid == 0:
            continue
        name = anatomy.label_names.get(int(lid))
        lut[int(lid)] = name_to_id[role_of_name.get(name, "soft_tissue") if name is not None else "soft_tissue"]
    keys = np.array(sorted(lut))
    vals = np.array([lut[k] for k in keys], dtype=np.uint8)
    return vals[np.searchsorted(keys, raw)]


def read_imported(anatomy, image=None, seed: int = 0):
    """Read an ``ImportedAnatomy``; synthesise its CT with ``image`` (scene.ImageSettings) if it has none."""
    import SimpleITK as sitk

    from . import AnatomyVolume
    paths = [anatomy.labels_path] + ([anatomy.image_path] if anatomy.image_path else [])
    for p in paths:
        if not Path(p).exists():
            raise FileNotFoundError(f"imported anatomy file not found: {p}")
    limg = sitk.ReadImage(str(anatomy.labels_path))
    grid = Grid.from_sitk(limg)
    out = map_labels(sitk.GetArrayFromImage(limg).astype(np.int64), anatomy)
    if anatomy.image_path:
        cimg = sitk.ReadImage(str(anatomy.image_path), sitk.sitkFloat32)
        diff = grid.mismatch(Grid.from_sitk(cimg))
        if diff:
            raise ValueError(f"CT image {anatomy.image_path} is not on the label map's grid: {'; '.join(diff)}")
        img = sitk.GetArrayFromImage(cimg).astype(np.float32)
        source = "file"
    else:
        from ..scene import ImageSettings
        from .ct import ct_image
        img = ct_image(out, grid, np.random.default_rng([int(seed), 5150]), image or ImageSettings())
        source = "synthesised"
    counts = {L.PELVIS_LABELS[k]: int((out == k).sum()) for k in np.unique(out)}
    log.info("imported anatomy %s (%s image): %s", Path(anatomy.labels_path).name, source, counts)
    return AnatomyVolume(grid=grid, labels=out, image=img,
                         params={"labels_path": str(anatomy.labels_path), "image": source, "voxels": counts})


def export_anatomy(vol, out_dir: str | Path, ext: str = ".nii.gz") -> tuple[Path, Path]:
    """Write labels and image (NIfTI or MHA) with the grid geometry; returns their paths."""
    import SimpleITK as sitk

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lp, ip = out_dir / f"labels{ext}", out_dir / f"image{ext}"
    sitk.WriteImage(vol.grid.to_sitk(vol.labels.astype(np.uint8)), str(lp), useCompression=True)
    sitk.WriteImage(vol.grid.to_sitk(vol.image.astype(np.float32)), str(ip), useCompression=True)
    return lp, ip
