"""Malformed HTTP uploads, on SQLite and PostgreSQL: each gets its 4xx (or 507/503) JSON error with
its code, never a 500 or plain text, and leaves the database and the upload storage as they were."""
import io
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from service.models import Method, Submission

from tests.factories import register, uploads_on_disk, write_case

URL = "/api/v1/cases/affine-1/submissions"
SHAPE = (16, 20, 24)


@pytest.fixture
def case(api, data_dir):
    register(api.factory, write_case(data_dir, "affine-1", "test"))


def _npy(field=None) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.zeros(SHAPE + (3,), np.float32) if field is None else field)
    return buf.getvalue()


def _form(parts, boundary="b0und4ry") -> tuple[bytes, str]:
    """Raw multipart body from (name, value bytes, filename bytes or None, extra header lines)."""
    out = bytearray()
    for name, value, filename, extra in parts:
        disp = b'form-data; name="' + name + b'"' + (b'; filename="' + filename + b'"' if filename is not None else b"")
        out += b"--" + boundary.encode() + b"\r\nContent-Disposition: " + disp + b"\r\n" + extra + b"\r\n" + value + b"\r\n"
    out += b"--" + boundary.encode() + b"--\r\n"
    return bytes(out), f"multipart/form-data; boundary={boundary}"


def _upload_parts(filename=b"f.npy", method=b"m", extra_parts=(), file_extra=b""):
    return [(b"method", method, None, b""), (b"field", _npy(), filename, file_extra), *extra_parts]


def _post(api, parts=None, boundary="b0und4ry", headers=None, content_type=None, body=None):
    if body is None:
        body, ctype = _form(parts if parts is not None else _upload_parts(), boundary)
    else:
        ctype = None
    h = {**api.auth, "Content-Type": content_type or ctype, **(headers or {})}
    return api.client.post(URL, content=body, headers=h)


def _state(api):
    with api.factory() as s:
        return (s.scalar(select(func.count(Submission.id))), s.scalar(select(func.count(Method.id))),
                uploads_on_disk(api.settings))


MANY_HEADERS = {f"x-h{i}": "1" for i in range(100)}
CASES = [
    # (id, request kwargs, status, code)
    ("nul in filename", dict(parts=_upload_parts(filename=b"f\x00.npy")), 422, "bad_filename"),
    ("4000-char filename", dict(parts=_upload_parts(filename=b"a" * 4000 + b".npy")), 422, "bad_filename"),
    ("rtl override in filename", dict(parts=_upload_parts(filename="f\u202eypn.npy".encode())), 422, "bad_filename"),
    ("filename not utf-8", dict(parts=_upload_parts(filename=b"\xff\xfe.npy")), 422, "bad_filename"),
    ("path in filename is only its base name", dict(parts=_upload_parts(filename=b"../../etc/f.exe")), 415,
     "unknown_format"),
    # method names: service.names holds the one rule once it is merged (code bad_method_name)
    ("nul in method", dict(parts=_upload_parts(method=b"m\x00x")), 422, ("bad_method", "bad_method_name")),
    ("crlf in method", dict(parts=_upload_parts(method=b"m\r\nx")), 422, ("bad_method", "bad_method_name")),
    ("rtl override in method", dict(parts=_upload_parts(method="m\u202ex".encode())), 422,
     ("bad_method", "bad_method_name")),
    ("boundary of 300 chars", dict(boundary="b" * 300), 400, "bad_content_type"),
    ("boundary of 71 chars", dict(boundary="b" * 71), 400, "bad_content_type"),
    ("200k-char content-type", dict(content_type="multipart/form-data; boundary=b0und4ry; x=" + "a" * 200_000), 431,
     "header_too_large"),
    ("2k-char content-type", dict(content_type="multipart/form-data; boundary=b0und4ry; x=" + "a" * 2000), 400,
     "bad_content_type"),
    ("100 headers", dict(headers=MANY_HEADERS), 431, "header_too_large"),
    ("one 16 KiB header", dict(headers={"x-big": "a" * 16384}), 431, "header_too_large"),
    ("10,000 parts of one name", dict(parts=_upload_parts(extra_parts=[(b"units", b"mm", None, b"")] * 10_000)), 422,
     "duplicate_field"),
    ("10,000 parts of distinct names",
     dict(parts=_upload_parts(extra_parts=[(b"x%d" % i, b"1", None, b"") for i in range(10_000)])), 413,
     "too_many_parts"),
    ("two files", dict(parts=_upload_parts(extra_parts=[(b"field", _npy(), b"g.npy", b"")])), 422, "duplicate_field"),
    ("file under another name", dict(parts=_upload_parts(extra_parts=[(b"other", b"1", b"g.npy", b"")])), 422,
     "unexpected_file"),
    ("20 KiB part header", dict(parts=_upload_parts(file_extra=b"X-Pad: " + b"a" * 20_000 + b"\r\n")), 400,
     "bad_multipart"),
    ("50 part headers", dict(parts=_upload_parts(file_extra=b"".join(b"X-%d: 1\r\n" % i for i in range(50)))), 400,
     "bad_multipart"),
    ("body cut inside the file", dict(body=_form(_upload_parts())[0][:5000]), 400, "bad_multipart"),
    ("no parts at all", dict(body=b"--b0und4ry--\r\n", content_type="multipart/form-data; boundary=b0und4ry"), 422,
     "missing_file"),
    ("not multipart", dict(body=b"{}", content_type="application/json"), 415, "not_multipart"),
]


@pytest.mark.parametrize("kw,status,code", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_malformed_upload_is_a_json_4xx_and_changes_nothing(api, case, kw, status, code):
    kw = dict(kw)
    if "body" in kw and "content_type" not in kw:
        kw["content_type"] = "multipart/form-data; boundary=b0und4ry"
    before = _state(api)
    r = _post(api, **kw)
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"].startswith("application/json")
    err = r.json()["error"]
    assert err["code"] in ((code,) if isinstance(code, str) else code) and err["message"] and "hint" in err
    assert _state(api) == before == (0, 0, [])


def test_a_good_upload_through_the_same_helpers_is_accepted(api, case):
    """The malformed cases above differ from this one in one thing each."""
    r = _post(api)
    assert r.status_code == 202, r.text
    n_sub, n_methods, files = _state(api)
    assert (n_sub, n_methods, len(files)) == (1, 1, 1)


def test_json_bodies_of_other_routes_are_limited(api):
    r = api.client.post("/api/v1/methods", headers=api.auth,
                        content=b'{"name": "x", "description": "' + b"a" * (2 << 20) + b'"}')
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"

    def chunks():  # no Content-Length: counted while it streams
        yield b'{"name": "x", "description": "'
        for _ in range(40):
            yield b"a" * 65536
        yield b'"}'
    r = api.client.post("/api/v1/methods", headers={**api.auth, "Content-Type": "application/json"}, content=chunks())
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"
    with api.factory() as s:
        assert s.scalar(select(func.count(Method.id))) == 0


# -- storage that cannot be written ---------------------------------------------------

def _no_paths(api, r):
    assert str(api.settings.data_dir) not in r.text and "/tmp/" not in r.text and "uploads/" not in r.text


def test_unwritable_upload_dir_is_503_without_a_path(api, case):
    api.settings.uploads_dir.mkdir(parents=True, exist_ok=True)
    (api.settings.uploads_dir / ".tmp").write_text("not a directory")
    r = _post(api)
    assert r.status_code == 503 and r.json()["error"]["code"] == "storage_unavailable", r.text
    _no_paths(api, r)
    n_sub, n_methods, _ = _state(api)
    assert (n_sub, n_methods) == (0, 0)


@pytest.fixture
def small_tmpfs(api):
    """A 64 KiB tmpfs mounted on the uploads dir (needs mount rights; skipped without them)."""
    d = api.settings.uploads_dir
    d.mkdir(parents=True, exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(d)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def test_full_upload_dir_is_507_without_a_path(api, case, small_tmpfs):
    r = _post(api)  # 92 kB of field into 64 KiB
    assert r.status_code == 507 and r.json()["error"]["code"] == "storage_full", r.text
    _no_paths(api, r)
    assert _state(api)[:2] == (0, 0) and not list((small_tmpfs / ".tmp").iterdir())


def test_read_only_upload_dir_is_503_without_a_path(api, case, small_tmpfs):
    subprocess.run(["mount", "-o", "remount,ro", str(small_tmpfs)], check=True)
    r = _post(api)
    assert r.status_code == 503 and r.json()["error"]["code"] == "storage_unavailable", r.text
    _no_paths(api, r)
    assert _state(api)[:2] == (0, 0)


# -- the filed attack, over HTTP ---------------------------------------------------------

def _attack_files(api, tmp_path):
    """MHA/NRRD uploads that point ITK at a real server file holding a perfect answer."""
    import SimpleITK as sitk

    from solver.grid import Grid

    from tests.factories import truth_inverse

    grid = Grid.from_dict(api.client.get("/api/v1/cases/affine-1").json()["grid"])
    secret = tmp_path / "secret.raw"
    truth_inverse(api.settings.data_dir / "cases" / "test" / "affine-1.h5").astype(np.float32).tofile(secret)
    fifo = tmp_path / "server.fifo"
    os.mkfifo(fifo)
    zeros = grid.to_sitk(np.zeros(grid.shape + (3,), np.float32), is_vector=True)
    sitk.WriteImage(zeros, str(tmp_path / "z.mha"))
    sitk.WriteImage(zeros, str(tmp_path / "z.nrrd"))
    mha = (tmp_path / "z.mha").read_bytes()
    head, _, data = (tmp_path / "z.nrrd").read_bytes().partition(b"\n\n")
    out = {}
    for target in (secret, fifo, "/dev/zero"):
        line = f"ElementDataFile : {target}\n".encode()
        out[f"mha->{Path(target).name}"] = ("f.mha", mha.replace(b"ElementDataFile = LOCAL", line + b"ElementDataFile = LOCAL"))
        out[f"nrrd->{Path(target).name}"] = ("f.nhdr", head + f"\ndata file: {target}\n\n".encode() + data)
    return out, fifo


def test_files_pointing_at_server_files_are_refused_over_http(api, case, tmp_path):
    files, fifo = _attack_files(api, tmp_path)
    for label, (name, payload) in files.items():
        r = api.upload("affine-1", payload, filename=name, method="attack")
        assert r.status_code == 422 and r.json()["error"]["code"] == "external_data", (label, r.text)
    with pytest.raises(OSError):  # nobody holds the FIFO open for reading: a non-blocking writer gets ENXIO
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    assert _state(api) == (0, 0, [])


# -- malformed files, over HTTP ------------------------------------------------------

def _case_grid():
    from tests.factories import affine_case

    return affine_case().grid


def _sitk_bytes(tmp_path, name, field, grid=None, compress=False):
    import SimpleITK as sitk

    grid = grid or _case_grid()
    p = tmp_path / ("w" + name[name.index("."):])
    sitk.WriteImage(grid.to_sitk(field, is_vector=field.ndim == 4), str(p), compress)
    return p.read_bytes()


def _f32(shape=None, fill=0.0):
    return np.full((shape or SHAPE) + (3,), fill, np.float32)


def _nifti_bomb(tmp_path):
    import gzip

    import nibabel as nib

    h = nib.Nifti1Header()
    h.set_data_shape((10000, 10000, 10000, 1, 3))
    h.set_data_dtype(np.float32)
    h["vox_offset"], h["magic"] = 352, b"n+1"
    return gzip.compress(h.binaryblock + b"\0" * 4 + bytes(1 << 12))


def _h5(build):
    import h5py

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        build(f)
    return buf.getvalue()


def _npz_bomb():
    buf = io.BytesIO()
    np.savez_compressed(buf, displacement=np.zeros((96, 96, 96, 3), np.float32))
    return buf.getvalue()


def _cut(data: bytes) -> bytes:
    return data[: int(len(data) * 0.7)]


def _other_grid():
    from solver.grid import Grid

    return Grid(**{**_case_grid().to_dict(), "size": (23, 20, 16)})


def _with_nan(a):
    a = a.copy()
    a[3, 4, 5, 1] = np.nan
    return a


FILES = [
    # (id, filename, bytes builder (tmp_path) -> bytes, status, code)
    ("truncated nii.gz", "f.nii.gz", lambda t: _cut(_sitk_bytes(t, "f.nii.gz", _f32(fill=1.5))), 422, "corrupt_file"),
    ("garbage mha", "f.mha", lambda t: np.random.default_rng(0).bytes(4000), 422, "corrupt_file"),
    ("garbage nrrd", "f.nrrd", lambda t: b"NRRD0004\n" + np.random.default_rng(1).bytes(4000), 422,
     "corrupt_file"),
    ("garbage h5", "f.h5", lambda t: np.random.default_rng(2).bytes(4000), 422, "corrupt_file"),
    ("empty npz", "f.npz", lambda t: b"", 422, "corrupt_file"),
    ("mha with detached raw", "f.mhd", lambda t: _sitk_bytes(t, "f.mha", _f32()).replace(
        b"ElementDataFile = LOCAL", b"ElementDataFile = f.raw"), 422, "external_data"),
    ("mha lowercase key", "f.mha", lambda t: _sitk_bytes(t, "f.mha", _f32()).replace(
        b"ElementDataFile = LOCAL", b"elementdatafile: /etc/hostname\nElementDataFile = LOCAL"), 422, "external_data"),
    ("nrrd data file", "f.nhdr", lambda t: _sitk_bytes(t, "f.nrrd", _f32()).replace(
        b"\n\n", b"\ndata file: ../../physreg.db\n\n", 1), 422, "external_data"),
    ("mha bomb", "f.mha", lambda t: _sitk_bytes(t, "f.mha", _f32(), compress=True).replace(
        b"DimSize = 24 20 16", b"DimSize = 4000 4000 4000"), 413, "too_large"),
    ("nifti bomb", "f.nii.gz", _nifti_bomb, 413, "too_large"),
    ("npz bomb", "f.npz", lambda t: _npz_bomb(), 413, "too_large"),
    ("hdf5 external link", "f.h5", lambda t: _h5(lambda f: f.__setitem__(
        "displacement", __import__("h5py").ExternalLink("/etc/hostname", "/x"))), 422, "hdf5_external_refused"),
    ("int16 mha", "f.mha", lambda t: _sitk_bytes(t, "f.mha", np.zeros(SHAPE + (3,), np.int16)), 422, "bad_dtype"),
    ("scalar nrrd", "f.nrrd", lambda t: _sitk_bytes(t, "f.nrrd", np.zeros(SHAPE, np.float32)), 422,
     "bad_components"),
    ("nan in mha", "f.mha", lambda t: _sitk_bytes(t, "f.mha", _with_nan(_f32())), 422, "non_finite"),
    ("wrong grid nifti", "f.nii.gz", lambda t: _sitk_bytes(t, "f.nii.gz", _f32((16, 20, 23)), _other_grid()), 422,
     "wrong_grid"),
    ("text mha", "f.mha", lambda t: _sitk_bytes(t, "f.mha", _f32()).replace(b"BinaryData = True",
                                                                             b"BinaryData = False"), 422,
     "unsupported_encoding"),
    ("ascii nrrd", "f.nrrd", lambda t: _sitk_bytes(t, "f.nrrd", _f32()).replace(b"encoding: raw", b"encoding: ascii"),
     422, "unsupported_encoding"),
]


@pytest.mark.parametrize("filename,build,status,code", [f[1:] for f in FILES], ids=[f[0] for f in FILES])
def test_malformed_file_is_a_json_4xx_and_changes_nothing(api, case, tmp_path, filename, build, status, code):
    payload = build(tmp_path)
    r = api.upload("affine-1", payload, filename=filename)
    assert r.status_code == status, r.text[:300]
    assert r.json()["error"]["code"] == code, r.text[:300]
    assert _state(api) == (0, 0, [])


def test_an_unexpected_server_error_is_json_without_details(settings):
    """A database that cannot be reached (every session fails): 500, JSON, no traceback or path."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    def broken():
        raise RuntimeError(f"cannot open {settings.data_dir}/physreg.db")

    with TestClient(create_app(settings, session_factory=broken), raise_server_exceptions=False) as c:
        r = c.get("/api/v1/suites")
    assert r.status_code == 500 and r.headers["content-type"].startswith("application/json")
    assert r.json()["error"]["code"] == "internal_error" and str(settings.data_dir) not in r.text
