"""Leftovers of killed uploads: temp files cleaned at service start, orphaned stored files found and removed."""
import asyncio
import os
import time

import numpy as np
import pytest

from service.orphans import in_use
from service.storage import clean_tmp, commit_upload, find_orphans, lock_in_use, receive_upload, remove_orphans

from tests.factories import add_submission, make_settings, register, write_case


def _old(path, age_s=7200.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * 100)
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_find_and_remove_orphans_keeps_every_referenced_file(fresh_db, data_dir):
    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    register(factory, write_case(data_dir))
    sid = add_submission(factory, settings, "affine-1", np.zeros((16, 20, 24, 3)))
    kept = [p for p in settings.uploads_dir.rglob("*") if p.is_file()]
    for p in kept:  # referenced and old: still kept
        os.utime(p, (time.time() - 7200, time.time() - 7200))
    orphan = _old(settings.uploads_dir / "1" / "0123abcd.npy")
    tmp = _old(settings.uploads_dir / ".tmp" / "tmp-dead.nii.gz")
    young = settings.uploads_dir / "1" / "being-committed.npy"
    young.write_bytes(b"y")
    found = find_orphans(settings)
    assert found.stored == [orphan] and found.tmp == [tmp] and found.nbytes == 200
    assert sid and len(kept) == 1
    removed = remove_orphans(settings)
    assert removed.stored == [orphan] and removed.tmp == [tmp]
    assert all(p.exists() for p in kept) and young.exists() and not orphan.exists() and not tmp.exists()
    assert find_orphans(settings).stored == [] and find_orphans(settings, min_age_s=0).stored == [young]


def test_service_start_removes_temp_files_no_live_receiver_holds(db, settings):
    from fastapi.testclient import TestClient

    from service.app import create_app

    killed = settings.uploads_dir / ".tmp" / "tmp-killed.npy"  # its receiver died: no lock, however young
    killed.parent.mkdir(parents=True)
    killed.write_bytes(b"x")
    live = settings.uploads_dir / ".tmp" / "tmp-in-flight.npy"  # another process is receiving it now
    live.write_bytes(b"z")
    fd = lock_in_use(live)
    try:
        with TestClient(create_app(settings, session_factory=db)) as c:
            assert c.get("/healthz").status_code == 200
        assert not killed.exists() and live.exists()
        assert clean_tmp(settings.uploads_dir) == [] and live.exists()
        with pytest.raises(BlockingIOError):
            lock_in_use(live)
    finally:
        os.close(fd)
    assert clean_tmp(settings.uploads_dir) == [live] and not live.exists()


def test_a_received_upload_is_locked_until_committed_or_discarded(tmp_path):
    from tests.factories import MULTIPART_CT, multipart_body

    for finish in ("commit", "discard"):
        body, _ = multipart_body(1)
        up = asyncio.run(receive_upload(MULTIPART_CT, body, tmp_path / "uploads" / ".tmp", limit=4 << 20))
        assert in_use(up.path) and clean_tmp(tmp_path / "uploads") == [] and up.path.exists()
        if finish == "commit":
            commit_upload(up, tmp_path, case_pk=1)
            assert up.path.exists() and not in_use(up.path)
        else:
            up.discard()
            assert not up.path.exists() and up.lock_fd is None
