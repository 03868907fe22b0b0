"""Exports: NIfTI files of a case, exported from its bundle once and cached in the store under
exports/<case pk>/ (service.blobs), and the leaderboard as CSV or JSON (``physreg admin export``)."""
from __future__ import annotations

import logging
import tempfile
import threading
from pathlib import Path

import numpy as np

from .blobs import BlobStore, LocalStore
from .models import Case

log = logging.getLogger(__name__)

PUBLIC_FILES = ("reference.nii.gz", "deformed.nii.gz", "reference_labels.nii.gz")
# Served for public cases of public suites only; never for a hidden suite.
TRUTH_FILES: dict[str, tuple[str, type]] = {
    "truth_forward.nii.gz": ("truth/forward", np.float32),
    "truth_inverse.nii.gz": ("truth/inverse", np.float32),
    "truth_valid.nii.gz": ("truth/valid", np.uint8),
    "deformed_labels.nii.gz": ("deformed/labels", np.uint8),
}
_lock = threading.Lock()


def truth_visible(case: Case) -> bool:
    """Whether a case's truth may be shown: the case and its suite are both public."""
    return case.visibility == "public" and case.suite.visibility == "public"


def servable_files(case: Case) -> tuple[str, ...]:
    """Names of the case files that may be downloaded."""
    return PUBLIC_FILES + (tuple(TRUTH_FILES) if truth_visible(case) else ())


def _store(where: Path | BlobStore) -> BlobStore:
    return where if isinstance(where, BlobStore) else LocalStore(where)


def export_file(case: Case, name: str, exports: Path | BlobStore) -> Path:
    """A local path of the exported file (written on first use, and again once the bundle is newer).

    ``exports``: the exports store (or its folder, ``settings.exports_dir``), keys ``<case pk>/<name>``.
    The caller checks ``name in servable_files``."""
    from solver.bundle import BundleReader, export_public_nifti

    store = _store(exports)
    key = f"{case.id}/{name}"
    bundle = store.local_path(case.path)  # a bundle path (absolute): served as it is by a local store

    def fresh() -> bool:
        return store.exists(key) and store.stat(key).mtime_ns >= bundle.stat().st_mtime_ns

    if fresh():
        return store.local_path(key)
    with _lock:
        if fresh():
            return store.local_path(key)
        with tempfile.TemporaryDirectory(prefix=".export-") as tmp:
            if name in PUBLIC_FILES:
                written = export_public_nifti(bundle, tmp)
            else:
                import SimpleITK as sitk

                dataset, dtype = TRUTH_FILES[name]
                with BundleReader(bundle) as b:
                    img = b.grid.to_sitk(b.array(dataset).astype(dtype))
                written = {name: Path(tmp) / name}
                sitk.WriteImage(img, str(written[name]), useCompression=True)
            for n, p in written.items():
                store.write_atomic(f"{case.id}/{n}", p)
        log.info("exported %s of case %s", name, case.case_id)
    return store.local_path(key)


EXPORT_FORMATS = ("csv", "json")


def export_leaderboard(session, query, fmt: str = "csv") -> str:
    """The leaderboard of ``query`` (a ``service.leaderboard.Query``) as CSV or JSON text, exactly as
    ``GET /api/v1/leaderboard`` serves it (the hidden-suite policy included)."""
    from . import leaderboard as lb
    from .schemas import Leaderboard

    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"format {fmt!r}: one of {', '.join(EXPORT_FORMATS)}")
    board = lb.build(session, query)
    return lb.to_csv(board) if fmt == "csv" else Leaderboard(**board).model_dump_json(indent=2) + "\n"
