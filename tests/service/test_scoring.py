"""process_submission: claim, score with solver.scoring, store Score rows, fail visibly, stay idempotent."""
from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import func, select

from service import crud
from service.models import Score, Submission, utcnow
from service.scoring import TruthCache, process_submission
from solver.fields import norm

from tests.factories import add_submission, register, truth_inverse, write_case


@pytest.fixture
def case(db, data_dir):
    path = write_case(data_dir)
    register(db, path)
    return path


def _status(db, sid):
    with db() as s:
        return s.get(Submission, sid)


def test_exact_inverse_scores_the_recorded_truth_self_score(db, settings, case):
    sid = add_submission(db, settings, "affine-1", truth_inverse(case))
    process_submission(sid, db, settings, cache=TruthCache(1))
    sub = _status(db, sid)
    assert sub.status == "scored" and sub.error is None and sub.attempts == 1
    with db() as s:
        scores = crud.scores_of(s, sid)
        recorded = crud.get_case(s, "affine-1").truth_self_score
    for region in ("domain", "prostate", "soft_tissue"):
        for stat in ("mean", "p95", "max"):
            assert scores[region]["eps_abs"][stat] == pytest.approx(recorded[region][stat], abs=1e-6)


def test_zero_field_scores_the_true_displacement(db, settings, case):
    from solver.bundle import BundleReader

    sid = add_submission(db, settings, "affine-1", np.zeros_like(truth_inverse(case)))
    process_submission(sid, db, settings, cache=TruthCache(1))
    with BundleReader(case) as b:
        u = norm(b.array("truth/forward").astype(np.float64))[b.array("truth/valid")]
    with db() as s:
        eps = crud.scores_of(s, sid)["domain"]["eps_abs"]
    assert eps["mean"] == pytest.approx(u.mean(), rel=1e-6)
    assert eps["max"] == pytest.approx(u.max(), rel=1e-6)


def test_second_run_is_a_no_op(db, settings, case):
    sid = add_submission(db, settings, "affine-1", truth_inverse(case))
    process_submission(sid, db, settings)
    with db() as s:
        n = s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid))
    process_submission(sid, db, settings)
    sub = _status(db, sid)
    assert sub.status == "scored" and sub.attempts == 1
    with db() as s:
        assert s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid)) == n > 0


def test_unreadable_field_fails_with_the_reason_and_stays_visible(db, settings, case):
    sid = add_submission(db, settings, "affine-1", np.zeros((3, 4, 5, 3), np.float32))
    process_submission(sid, db, settings)
    sub = _status(db, sid)
    assert sub.status == "failed" and sub.error.startswith("wrong_grid") and sub.finished_at is not None
    with db() as s:
        assert s.scalar(select(func.count(Score.id)).where(Score.submission_id == sid)) == 0


def test_live_lease_is_not_taken_but_an_expired_one_is(db, settings, case):
    sid = add_submission(db, settings, "affine-1", truth_inverse(case), status="scoring", attempts=1,
                         lease_expires_at=utcnow() + timedelta(hours=1))
    process_submission(sid, db, settings)
    assert _status(db, sid).status == "scoring"
    with db() as s:
        s.get(Submission, sid).lease_expires_at = utcnow() - timedelta(seconds=1)
        s.commit()
        assert crud.requeue_stale(s, settings.max_attempts) == [sid]
    process_submission(sid, db, settings)
    sub = _status(db, sid)
    assert sub.status == "scored" and sub.attempts == 2


def test_gives_up_after_max_attempts(db, settings, case):
    sid = add_submission(db, settings, "affine-1", truth_inverse(case), status="scoring",
                         attempts=settings.max_attempts, lease_expires_at=utcnow() - timedelta(seconds=1))
    with db() as s:
        assert crud.requeue_stale(s, settings.max_attempts) == []
    sub = _status(db, sid)
    assert sub.status == "failed" and "attempts" in sub.error


def test_internal_error_is_retried_without_leaking_server_paths(db, settings, case):
    """A bundle that is briefly unreadable (being rebuilt) is not the participant's fault."""
    sid = add_submission(db, settings, "affine-1", truth_inverse(case))
    hidden = case.with_suffix(".moved")
    case.rename(hidden)
    process_submission(sid, db, settings, cache=TruthCache(1))
    sub = _status(db, sid)
    assert sub.status == "scoring" and "will be retried" in sub.error
    assert str(case.parent) not in sub.error and case.name not in sub.error
    hidden.rename(case)
    with db() as s:
        assert crud.requeue_stale(s, settings.max_attempts) == [sid]  # its lease was expired at once
    process_submission(sid, db, settings, cache=TruthCache(1))
    sub = _status(db, sid)
    assert sub.status == "scored" and sub.attempts == 2 and sub.error is None


def test_internal_error_fails_after_the_last_attempt(db, settings, case):
    sid = add_submission(db, settings, "affine-1", truth_inverse(case), attempts=settings.max_attempts - 1)
    case.rename(case.with_suffix(".moved"))
    process_submission(sid, db, settings, cache=TruthCache(1))
    sub = _status(db, sid)
    assert sub.status == "failed" and sub.error.startswith("internal error") and sub.finished_at is not None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_numpy_and_compiled_paths_store_the_same_scores(db, settings, case, monkeypatch, dtype):
    rng = np.random.default_rng(3)
    field = (truth_inverse(case) + rng.normal(0.0, 0.4, truth_inverse(case).shape)).astype(dtype)
    stored = {}
    for kernels in ("numpy", "numba"):
        monkeypatch.setenv("PHYSREG_KERNELS", kernels)
        sid = add_submission(db, settings, "affine-1", field, method=f"m-{kernels}")
        process_submission(sid, db, settings, cache=TruthCache(1))
        with db() as s:
            stored[kernels] = crud.scores_of(s, sid)
    a, b = stored["numpy"], stored["numba"]
    assert a.keys() == b.keys() and "prostate" in a
    for region in a:
        for metric in a[region]:
            for stat, v in a[region][metric].items():
                w = b[region][metric][stat]
                assert (v is None) == (w is None) and (v is None or w == pytest.approx(v, abs=1e-6)), (region, metric)


def test_float32_upload_is_kept_float32_only_when_no_conversion_is_needed(tmp_path, case):
    from service.ingest import Declared, load_submission
    from solver.bundle import BundleReader

    with BundleReader(case) as b:
        grid = b.grid
    f = np.random.default_rng(1).normal(size=grid.shape + (3,)).astype(np.float32)
    np.save(tmp_path / "f.npy", f)
    kept = load_submission(tmp_path / "f.npy", "f.npy", grid, Declared(), keep_float32=True)
    assert kept.dtype == np.float32 and np.array_equal(kept, f)
    full = load_submission(tmp_path / "f.npy", "f.npy", grid, Declared())
    assert full.dtype == np.float64 and np.array_equal(full, f.astype(np.float64))
    ras = load_submission(tmp_path / "f.npy", "f.npy", grid, Declared(frame="ras"), keep_float32=True)
    assert ras.dtype == np.float64 and np.array_equal(ras[..., 0], -f[..., 0].astype(np.float64))
