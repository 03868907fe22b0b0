"""Service configuration from the environment (prefix ``PHYSREG_``, DESIGN.md "Configuration")."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger(__name__)

# Without a registered case the upload limit falls back to this cap.
FALLBACK_UPLOAD_MB = 512.0
# A float32 (Z,Y,X,3) field of the largest case times this factor: float64 uploads and headers still fit.
UPLOAD_SIZE_FACTOR = 2.5
MIN_UPLOAD_MB = 1.0


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PHYSREG_", extra="ignore")

    data_dir: Path = Field(Path("./data"), description="bundles (cases/), uploads, exports")
    database_url: str = Field("", description="default sqlite:///<DATA_DIR>/physreg.db")
    broker_url: str = Field("", description="empty: embedded worker; redis://...: Celery workers")
    max_upload_mb: float | None = Field(None, description="default: sized to the largest registered case")
    submissions_per_day: int = Field(50, ge=0, description="per method per suite per UTC day; 0: no limit")
    team_submissions_per_day: int = Field(200, ge=0, description="per team per suite per UTC day over all its "
                                          "methods, so new method names do not lift the limit; 0: no limit")
    cors_origins: list[str] = Field(default_factory=list, description="CORS is off when empty")
    admin_token: str | None = Field(None, description="enables the /api/v1/admin routes when set")
    lease_s: float = Field(600.0, gt=0, description="a submission in 'scoring' longer than this is requeued")
    max_attempts: int = Field(3, ge=1, description="scoring attempts before a submission is failed")
    truth_cache_size: int = Field(2, ge=0, description="case truths kept in memory by a worker")
    embedded_worker: bool = Field(True, description="run the embedded scorer inside the API when no broker is set")
    embedded_mode: Literal["process", "thread"] = Field("process", description="score in a child process "
                                                        "(API keeps its GIL) or in a thread of the API")
    sweep_interval_s: float = Field(10.0, gt=0, description="how often workers look for stale leases, dead "
                                    "scorers and queued submissions whose publish was lost")
    heartbeat_interval_s: float = Field(5.0, gt=0, description="a scorer refreshes its submission's heartbeat "
                                        "this often")
    heartbeat_timeout_s: float = Field(20.0, gt=0, description="an attempt whose scorer has not beaten for this "
                                       "long is retaken (one whose local process is gone: at once)")
    republish_after_s: float = Field(300.0, gt=0, description="broker mode: a sweep republishes a submission "
                                     "queued for longer than this (its message lost with a broker that restarted "
                                     "empty; a publish that failed is the outbox's)")
    max_queued: int = Field(500, ge=0, description="uploads get 429 while this many submissions are queued or "
                            "scoring; 0: no limit")
    tmp_grace_s: float = Field(60.0, ge=0, description="at start, partial uploads in uploads/.tmp untouched for "
                               "this long are removed (a live upload elsewhere keeps writing to its file)")
    leaderboard_cache_s: float = Field(2.0, ge=0, description="leaderboard responses are cached this long "
                                       "(dropped at once when this process scores; other workers: at most this stale)")
    access_log: bool = Field(True, description="uvicorn's access log, one line per request (off: the cached "
                             "leaderboard served about 18k instead of 10.5k req/s on 2 cores)")
    demo_suite: str = Field("pelvis-quick", description="suite built by `physreg serve` when no case exists")

    @model_validator(mode="after")
    def _default_database(self) -> "Settings":
        if not self.database_url:
            self.database_url = f"sqlite:///{(self.data_dir / 'physreg.db').as_posix()}"
        return self

    # -- derived paths -------------------------------------------------------
    @property
    def cases_dir(self) -> Path:
        """Folder of the case bundles (``data_dir/cases``)."""
        return self.data_dir / "cases"

    @property
    def uploads_dir(self) -> Path:
        """Folder of the stored uploads (``data_dir/uploads``)."""
        return self.data_dir / "uploads"

    @property
    def exports_dir(self) -> Path:
        """Folder of the exported case files (``data_dir/exports``)."""
        return self.data_dir / "exports"

    @property
    def embedded(self) -> bool:
        """True when scoring runs in-process (no broker URL set)."""
        return not self.broker_url

    def upload_limit_bytes(self, largest_case_voxels: int | None) -> int:
        """``max_upload_mb`` if set, else 2.5 × the float32 field size of the largest case."""
        if self.max_upload_mb is not None:
            return int(self.max_upload_mb * 1024 * 1024)
        if not largest_case_voxels:
            return int(FALLBACK_UPLOAD_MB * 1024 * 1024)
        return max(int(UPLOAD_SIZE_FACTOR * largest_case_voxels * 3 * 4), int(MIN_UPLOAD_MB * 1024 * 1024))
