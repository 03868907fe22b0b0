"""API schemas, split by use (Create / Public). Models are never returned raw."""
from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .names import METHOD_PATTERN

GRID_EXAMPLE = {"size": [160, 160, 96], "spacing": [1.0, 1.0, 1.5], "origin": [-80.0, -80.0, 0.0],
                "direction": [1, 0, 0, 0, 1, 0, 0, 0, 1]}
SELF_EXAMPLE = {"domain": {"mean": 0.004, "p95": 0.012, "max": 0.08},
                "prostate": {"mean": 0.003, "p95": 0.008, "max": 0.02}}


def _examples(*ex):
    return ConfigDict(json_schema_extra={"examples": list(ex)})


class ErrorDetail(BaseModel):
    code: str
    message: str
    hint: str = ""


class ErrorResponse(BaseModel):
    model_config = _examples({"error": {"code": "wrong_grid", "message": "field.nii.gz: spacing is (2, 2, 2) mm, "
                                        "expected (1, 1, 1.5) mm", "hint": "resample onto the deformed image's grid"}})
    error: ErrorDetail


class Health(BaseModel):
    model_config = _examples({"status": "ok", "database": "ok", "worker": "embedded", "cases": 6})
    status: str
    database: str
    worker: str
    cases: int


class MethodCreate(BaseModel):
    model_config = _examples({"name": "my-demons", "description": "SimpleITK diffeomorphic demons",
                              "url": "https://example.org/my-demons", "version": "1.2",
                              "parameters": {"iterations": 200, "sigma": 1.5}})
    name: str = Field(min_length=1, max_length=100, pattern=METHOD_PATTERN,
                      description="ASCII letters, digits and . _ + -, starting with a letter or digit")
    description: str = Field("", max_length=10_000)
    url: str = Field("", max_length=500)
    version: str = Field("", max_length=100)
    parameters: dict[str, Any] = Field(default_factory=dict)


class MethodPublic(BaseModel):
    model_config = _examples({"id": 1, "team": "mylab", "name": "my-demons", "description": "", "url": "",
                              "version": "1.2", "parameters": {"iterations": 200},
                              "created_at": "2026-12-12T06:00:00"})
    id: int
    team: str
    name: str
    description: str
    url: str
    version: str
    parameters: dict[str, Any]
    created_at: datetime


class SuitePublic(BaseModel):
    model_config = _examples({"name": "pelvis-v1", "description": "", "visibility": "public", "released": False,
                              "n_cases": 6, "splits": ["test", "train"], "load_kinds": ["pressure", "surface"]})
    name: str
    description: str
    visibility: Literal["public", "hidden"]
    released: bool
    n_cases: int
    splits: list[str]
    load_kinds: list[str]


class CaseSummary(BaseModel):
    case_id: str
    split: str
    load_kind: str
    load_scale: float | None
    magnitude_mm: float | None = Field(None, description="max |u| in mm; not shown for hidden cases")
    url: str


class SuiteDetail(SuitePublic):
    model_config = _examples({"name": "pelvis-v1", "description": "", "visibility": "public", "released": False,
                              "n_cases": 1, "splits": ["test"], "load_kinds": ["surface"],
                              "cases": [{"case_id": "pelvis-v1-001", "split": "test", "load_kind": "surface",
                                         "load_scale": 1.0, "magnitude_mm": 9.7,
                                         "url": "/api/v1/cases/pelvis-v1-001"}]})
    cases: list[CaseSummary]


class CasePublic(BaseModel):
    model_config = _examples({"case_id": "pelvis-v1-001", "suite": "pelvis-v1", "grid": GRID_EXAMPLE,
                              "organs": ["soft_tissue", "prostate", "bladder", "rectum"], "load_kind": "surface",
                              "load_scale": 1.0, "magnitude_mm": 9.7, "split": "test", "visibility": "public",
                              "truth_self_score": SELF_EXAMPLE, "solver_version": "0.1.0",
                              "files": {"deformed.nii.gz": "/api/v1/cases/pelvis-v1-001/files/deformed.nii.gz"}})
    case_id: str
    suite: str
    grid: dict[str, Any]
    organs: list[str]
    load_kind: str
    load_scale: float | None
    magnitude_mm: float | None = Field(None, description="max |u| in mm; not shown for hidden cases")
    split: str
    visibility: str
    truth_self_score: dict[str, Any] | None = Field(None, description="the resolution floor; not shown for hidden cases")
    solver_version: str
    files: dict[str, str]


class SubmissionAccepted(BaseModel):
    model_config = _examples({"id": 42, "status": "queued", "status_url": "/api/v1/submissions/42",
                              "duplicate": False, "sha256": "9f86d081884c7d65..."})
    id: int
    status: str
    status_url: str
    duplicate: bool
    sha256: str


class SubmissionPublic(BaseModel):
    model_config = _examples({
        "id": 42, "case_id": "pelvis-v1-001", "suite": "pelvis-v1", "team": "mylab", "method": "my-demons",
        "status": "scored", "error": None, "warnings": [], "format": "nifti", "convention": "inverse",
        "frame": "lps", "units": "mm", "runtime_s": 12.5, "sha256": "9f86d081884c7d65...", "size_bytes": 29491200,
        "attempts": 1, "created_at": "2026-12-12T06:00:00", "started_at": "2026-12-12T06:00:01",
        "finished_at": "2026-12-12T06:00:03", "scores_hidden": False, "metric_version": 1,
        "current_metric_version": 1,
        "scores": {"prostate": {"eps_abs": {"mean": 0.41, "std": 0.2, "median": 0.38, "p95": 0.8, "max": 1.3},
                                "dice": {"mean": 0.93}}}})
    id: int
    case_id: str
    suite: str
    team: str
    method: str
    status: Literal["queued", "scoring", "scored", "failed", "superseded"] = Field(
        description="superseded: scored, but a newer scored submission of the same method and case is on the board "
                    "in its place (its id in superseded_by)")
    superseded_by: int | None = Field(None, description="the newer submission the board shows instead of this one")
    error: str | None
    warnings: list[Any]
    format: str
    convention: str
    frame: str
    units: str
    runtime_s: float | None
    sha256: str
    size_bytes: int
    attempts: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    scores_hidden: bool = Field(description="true for a hidden suite whose per-case scores are not released")
    scores: dict[str, dict[str, dict[str, float]]] | None
    metric_version: int | None = Field(
        None, description="the metric definition these scores were computed with (solver.scoring.METRIC_VERSION; "
                          "0: before versions were recorded); null while unscored or hidden. An operator's "
                          "`physreg admin rescore` brings older rows to current_metric_version")
    current_metric_version: int = Field(description="this server's metric definition")


class LeaderboardRow(BaseModel):
    rank: int | None
    kind: Literal["method", "perfect", "identity"] = Field(description="method: a submitted method; perfect: the "
                                                           "truth's own inverse (the resolution floor); identity: "
                                                           "the zero field, computed from the truth")
    team: str | None
    method: str
    mean: float | None
    std: float | None
    display: str = Field(description="paper style mean(std)")
    cases_scored: int
    cases_missing: int
    mean_runtime_s: float | None
    cases: dict[str, float | None] | None = Field(None, description="per-case values (public or released suites, "
                                                  "with per_case=true)")
    truth_uncertainty_mm: float | None = Field(None, description="the board's truth uncertainty, repeated per row")


class Leaderboard(BaseModel):
    model_config = _examples({
        "suite": "pelvis-v1", "region": "prostate", "metric": "eps_abs", "stat": "mean", "unit": "mm",
        "better": "lower", "split": None, "load_kind": None, "n_cases": 6, "per_case_visible": True,
        "rows": [{"rank": None, "kind": "perfect", "team": None, "method": "perfect (truth inverse)", "mean": 0.004,
                  "std": 0.001, "display": "0.004(0.001)", "cases_scored": 6, "cases_missing": 0,
                  "mean_runtime_s": None, "cases": None},
                 {"rank": 1, "kind": "method", "team": "mylab", "method": "my-demons", "mean": 0.41, "std": 0.05,
                  "display": "0.410(0.050)", "cases_scored": 6, "cases_missing": 0, "mean_runtime_s": 12.5,
                  "cases": None}]})
    suite: str
    region: str
    metric: str
    stat: str
    unit: str
    better: str
    split: str | None
    load_kind: str | None
    n_cases: int
    per_case_visible: bool
    ladder_step: float | None = Field(None, description="hidden suites: values are rounded to this step and a "
                                      "team's method is shown only if it beats the team's best by more than it")
    truth_uncertainty_mm: float | None = Field(None, description="mean over the cases of their truth_uncertainty_mm "
                                               "for this region (mm metrics only; absent if a case lacks it)")
    uncertainty_note: str | None = None
    coverage_rule: str = Field("", description="which rows are ranked")
    ranked: bool = Field(True, description="false for context quantities (truth_disp): listed, never ranked")
    regions: list[str] = Field(default_factory=list, description="the suite's scored regions")
    rows: list[LeaderboardRow]


class TeamCreated(BaseModel):
    model_config = _examples({"team": "mylab", "token": "prb_0123abcd4567ef89_...",
                              "database": "postgresql+psycopg://physreg:***@db:5432/physreg"})
    team: str
    token: str
    database: str | None = Field(None, description="the database the team was written to (password hidden): "
                                 "the one this server reads tokens from")


class TeamCreate(BaseModel):
    model_config = _examples({"name": "mylab"})
    name: str = Field(min_length=1, max_length=100, description="team name (service.names rules)")


class SuiteRelease(BaseModel):
    released: bool = True
