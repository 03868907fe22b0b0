"""The storage interface's contract (service.blobs), once, for every store: a new store adds itself to STORES.

Plus the callers routed through it keep their behaviour: a bundle under cases/ is registered and
scored, an upload is committed under uploads/, and exports land under exports/.
"""
from __future__ import annotations

import io
import threading

import numpy as np
import pytest

from service.blobs import BadKey, BlobStore, LocalStore, check_key

STORES = {"local": lambda tmp_path: LocalStore(tmp_path / "store")}


@pytest.fixture(params=sorted(STORES))
def store(request, tmp_path) -> BlobStore:
    return STORES[request.param](tmp_path)


def _read(store: BlobStore, key: str) -> bytes:
    with store.open_read(key) as fh:
        return fh.read()


def test_write_read_stat_list_delete_round_trip(store, tmp_path):
    payload = bytes(range(256)) * 1000
    info = store.write_atomic("uploads/3/a.npy", payload)
    assert info.key == "uploads/3/a.npy" and info.size == len(payload)
    assert _read(store, "uploads/3/a.npy") == payload and store.exists("uploads/3/a.npy")
    assert store.stat("uploads/3/a.npy").size == len(payload)
    store.write_atomic("uploads/3/b.npy", io.BytesIO(b"from a stream"))
    src = tmp_path / "spool.bin"
    src.write_bytes(b"from a local file")
    store.write_atomic("exports/1/x.nii.gz", src)
    assert not src.exists()  # a path source is consumed
    assert _read(store, "exports/1/x.nii.gz") == b"from a local file"
    assert store.local_path("exports/1/x.nii.gz").read_bytes() == b"from a local file"
    assert [b.key for b in store.list()] == ["exports/1/x.nii.gz", "uploads/3/a.npy", "uploads/3/b.npy"]
    assert [b.key for b in store.list("uploads/")] == ["uploads/3/a.npy", "uploads/3/b.npy"]
    assert [b.key for b in store.list("uploads/3/b")] == ["uploads/3/b.npy"]
    assert store.list("cases/") == []
    assert store.delete("uploads/3/a.npy") is True and store.delete("uploads/3/a.npy") is False
    assert not store.exists("uploads/3/a.npy")
    with pytest.raises(FileNotFoundError):
        store.open_read("uploads/3/a.npy")
    with pytest.raises(FileNotFoundError):
        store.stat("uploads/3/a.npy")


def test_overwrite_is_atomic_for_a_concurrent_reader(store):
    """A reader sees the old blob or the whole new one, never a mix or a part (writes of 4 MiB)."""
    old, new = b"a" * (4 << 20), b"b" * (4 << 20)
    store.write_atomic("cases/s/c.h5", old)
    seen, stop = set(), threading.Event()

    def read():
        while not stop.is_set():
            data = _read(store, "cases/s/c.h5")
            seen.add((len(data), data[:1], data[-1:]))

    t = threading.Thread(target=read)
    t.start()
    try:
        for i in range(20):
            store.write_atomic("cases/s/c.h5", new if i % 2 == 0 else old)
    finally:
        stop.set()
        t.join()
    assert seen <= {(4 << 20, b"a", b"a"), (4 << 20, b"b", b"b")} and seen
    assert [b.key for b in store.list()] == ["cases/s/c.h5"]  # no temp file left, none listed


def test_uri_and_key_of_round_trip(store):
    store.write_atomic("uploads/7/f i.npy", b"x")
    uri = store.uri("uploads/7/f i.npy")
    assert store.key_of(uri) == "uploads/7/f i.npy"
    assert store.key_of("uploads/7/f i.npy") == "uploads/7/f i.npy"
    assert store.key_of(store.local_path("uploads/7/f i.npy")) == "uploads/7/f i.npy"


@pytest.mark.parametrize("key", ["", "/etc/passwd", "../x", "a/../../x", "a//b", "a/./b", "a\\b", "a\x00b",
                                 "a\nb", "x" * 1025])
def test_bad_keys_are_refused(store, key):
    with pytest.raises(BadKey):
        check_key(key)
    with pytest.raises(BadKey):
        store.write_atomic(key, b"x")
    with pytest.raises(BadKey):
        store.exists(key)


def test_a_path_outside_the_store_has_no_key(store, tmp_path):
    with pytest.raises(BadKey):
        store.key_of(tmp_path / "elsewhere" / "x.h5")


# -- the callers, through the store ----------------------------------------------------
def test_registered_bundle_is_scored_and_exported_through_the_store(fresh_db, data_dir):
    from service import crud
    from service.blobs import data_store
    from service.exports import export_file
    from service.registry import register_cases
    from service.scoring import process_submission

    from tests.factories import add_submission, make_settings, truth_inverse, write_case

    url, factory = fresh_db
    settings = make_settings(data_dir, url)
    bundle = write_case(data_dir)
    store = data_store(settings)
    store.write_atomic("cases/test/.half-written.h5.part-0123", b"not a bundle")  # a temp name: never registered
    assert [b.key for b in store.list("cases/")] == ["cases/test/affine-1.h5"]
    assert register_cases(settings) == ["affine-1"]
    sid = add_submission(factory, settings, "affine-1", truth_inverse(bundle))
    process_submission(sid, factory, settings)
    with factory() as s:
        case = crud.get_case(s, "affine-1")
        assert crud.scores_of(s, sid)["domain"]["eps_abs"]["mean"] == pytest.approx(
            case.truth_self_score["domain"]["mean"], abs=1e-6)
        path = export_file(case, "reference.nii.gz", settings.exports_dir)
    assert path == settings.exports_dir / str(case.id) / "reference.nii.gz"
    keys = [b.key for b in store.list("exports/")]
    assert keys == [f"exports/{case.id}/{n}" for n in ("deformed.nii.gz", "reference.nii.gz",
                                                       "reference_labels.nii.gz")]
    import SimpleITK as sitk

    from solver.bundle import BundleReader

    with BundleReader(bundle) as b:
        ref = b.array("reference/image").astype(np.float32)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(path))), ref)
