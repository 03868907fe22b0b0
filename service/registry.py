"""Case registration: bundles on disk become case rows (used by ``physreg serve`` and ``physreg admin import``)."""
from __future__ import annotations

import logging
from pathlib import Path

from . import crud
from .blobs import CASES, data_store
from .config import Settings
from .db import make_engine, make_session_factory, writing

log = logging.getLogger(__name__)


def register_cases(settings: Settings, paths=None) -> list[str]:
    """Register every bundle under the given paths (default <DATA_DIR>/cases/**.h5). Idempotent."""
    from solver.bundle import BundleError

    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    done = []
    try:
        for p in _bundles(settings, paths):
            with writing(factory()) as s:
                try:
                    case = crud.register_bundle(s, p)
                    s.commit()
                    done.append(case.case_id)
                except (BundleError, KeyError, ValueError, OSError) as exc:
                    s.rollback()
                    log.error("skipping %s: %s", p, exc)
    finally:
        engine.dispose()
    return done


def _bundles(settings: Settings, paths) -> list[Path]:
    """Local files of the bundles to register: the data store's ``cases/**.h5`` by default (service.blobs),
    else every ``.h5`` under the given files or folders (imported in place)."""
    if not paths:
        store = data_store(settings)
        return [store.local_path(b.key) for b in store.list(CASES + "/") if b.key.endswith(".h5")]
    return [p for root in paths for p in crud.bundle_paths(root)]
