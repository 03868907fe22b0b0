"""Cases read straight from bundles, for the experiments (which may score locally; the CI job
and the participant client go over HTTP only).

    case = LocalCase.open("data/cases/pelvis-quick/pelvis-quick-c00-exp1.h5")
    res = methods.run("demons", case.reference, case.deformed)
    scores = case.score(res.field)   # solver.scoring.score_field, inverse convention
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from solver.bundle import BundleReader
from solver.scoring import CaseTruth, score_field


@dataclass
class LocalCase:
    case_id: str
    path: Path
    scene: dict
    reference: sitk.Image
    deformed: sitk.Image
    truth: CaseTruth

    @classmethod
    def open(cls, path: str | os.PathLike) -> "LocalCase":
        """Read a case bundle: its images as float32 SimpleITK images, its scene and its truth."""
        with BundleReader(path) as b:
            grid = b.grid
            ref = grid.to_sitk(b.array("reference/image").astype(np.float32))
            dfm = grid.to_sitk(b.array("deformed/image").astype(np.float32))
            return cls(b.case_id, Path(path), b.scene, ref, dfm, CaseTruth.from_bundle(b))

    def score(self, field: sitk.Image | np.ndarray) -> dict:
        """Per-region scores of an inverse-convention field (solver.scoring.score_field)."""
        arr = sitk.GetArrayFromImage(field) if isinstance(field, sitk.Image) else field
        return score_field(self.truth, np.asarray(arr, np.float64), "inverse")

    def mean_disp(self, region: str = "prostate") -> float:
        """mean |u| over a scored region (the identity's ε_abs there)."""
        from solver.scoring import region_masks
        m = region_masks(self.truth.reference_labels, self.truth.labels_table, self.truth.valid)[region]
        return float(np.linalg.norm(self.truth.forward[m], axis=-1).mean())


def suite_cases(data_dir: str | os.PathLike, suite: str) -> list[Path]:
    """Bundles of a suite under ``<data_dir>/cases/<suite>/``, sorted."""
    return sorted((Path(data_dir) / "cases" / suite).glob("*.h5"))
