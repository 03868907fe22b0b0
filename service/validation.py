"""The dry run behind ``POST /api/v1/validate``: read, check and score an upload, store nothing.

Public cases only (the route refuses hidden ones): the report carries the scores and the
diagnostics (:mod:`service.diagnostics`), which on a hidden case would reveal its truth. The
upload goes through the same reader, limits and checks as a real submission, so a file that
validates is one the scorer accepts; nothing is written to the database, no quota is used.
The route runs one dry run at a time per process (it scores synchronously); a second one
meanwhile gets 429.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from solver.grid import Grid

    from .ingest import Declared

EXAMPLE = {
    "case_id": "pelvis-quick-c00-exp1", "stored": False, "format": "nifti",
    "declared": {"convention": "forward", "frame": "lps", "units": "mm"},
    "grid": {"match": "exact", "values_shape": [40, 48, 56, 3], "case_shape": [40, 48, 56]},
    "ok": False,
    "warnings": [{"code": "worse_than_zero", "message": "worse than doing nothing: 1.98 mm against 1.14 mm for the "
                  "zero field (mean ε over the 5210 voxels that move more than 0.5 mm); did you swap fixed and "
                  "moving?"}],
    "diagnostics": {"voxels": "valid voxels with true |u| > 0.5 mm", "n_voxels": 5210,
                    "declared_eps_abs_mean": 1.98, "zero_field_eps_abs_mean": 1.14,
                    "readings": [{"reading": "convention=inverse", "code": "convention_suspected",
                                  "eps_abs_mean": 0.61}], "warnings": []},
    "would_score": {"prostate": {"eps_abs": {"mean": 2.1, "std": 0.9, "median": 2.0, "p95": 3.6, "max": 4.4}}},
}


class ValidationReport(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [EXAMPLE]})
    case_id: str
    stored: bool = Field(False, description="always false: a dry run stores nothing and uses no quota")
    format: str
    declared: dict[str, str]
    grid: dict[str, Any] = Field(description="match: exact (the case grid) or half_resolution (upsampled "
                                 "trilinearly, as the scorer does)")
    ok: bool = Field(description="true when no warning was raised")
    warnings: list[dict[str, Any]] = Field(description="what the submission page would say, in plain words")
    diagnostics: dict[str, Any] = Field(description="mean ε of the declared reading, the zero field and every "
                                        "alternative reading, over the voxels that move")
    would_score: dict[str, dict[str, dict[str, float | None]]] = Field(
        description="the per-region scores this upload would get as declared")


def dry_run(path: Path, filename: str, case_id: str, grid: Grid, truth_loader, declared: Declared) -> dict:
    """The report of :class:`ValidationReport` for one upload read as ``declared``. Raises IngestError."""
    from solver.scoring import score_field

    from .diagnostics import assess
    from .ingest import canonicalize, default_max_bytes, read_field
    from .ingest.submission import source_grid

    raw = read_field(Path(path), filename, default_max_bytes(grid))
    src = source_grid(raw, grid, filename)
    field = canonicalize(raw, grid, declared, filename)
    truth = truth_loader()
    scores = score_field(truth, field, declared.convention)
    a = assess(truth, field, declared, raw=raw)
    return {"case_id": case_id, "stored": False, "format": raw.format,
            "declared": {"convention": declared.convention, "frame": declared.frame, "units": declared.units},
            "grid": {"match": "exact" if src is grid else "half_resolution",
                     "values_shape": list(raw.values.shape), "case_shape": list(grid.shape),
                     "file_geometry": raw.grid is not None},
            "ok": not a.warnings, "warnings": a.warnings, "diagnostics": a.to_dict(),
            "would_score": {region: {k: v for k, v in metrics.items() if k != "n_voxels"}
                            for region, metrics in scores.items()}}
