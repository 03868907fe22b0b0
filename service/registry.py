"""Case registration: bundles on disk become case rows (used by ``physreg serve`` and ``physreg admin import``)."""
from __future__ import annotations

import logging

from . import crud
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
        for root in paths or [settings.cases_dir]:
            for p in crud.bundle_paths(root):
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
