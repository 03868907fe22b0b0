"""Uploads that try to make the server read its own files, block on a FIFO or device, or slip a
header past the parser: each is refused with its code, and nothing outside the upload is opened."""
import os
import threading

import numpy as np
import pytest
import SimpleITK as sitk

from service.api.errors import http_status
from service.ingest import IngestError, read_field
from service.ingest.itk_sandbox import itk_header_info
from solver.grid import Grid

GRID = Grid(size=(6, 5, 4), spacing=(1.5, 2.0, 2.5), origin=(10.0, -20.0, 30.0))
SECRET = np.arange(np.prod(GRID.shape) * 3, dtype=np.float32).reshape(GRID.shape + (3,)) / 7.0


def _mha(path, field=SECRET, compress=False):
    """A single-file MetaImage as SimpleITK writes it (written as .mha, then named ``path``)."""
    tmp = path.with_name(path.name + ".tmp.mha")
    sitk.WriteImage(GRID.to_sitk(field, is_vector=True), str(tmp), compress)
    return tmp.rename(path)


def _secret_raw(tmp_path):
    raw = tmp_path / "server_secret.raw"
    SECRET.tofile(raw)
    return raw


def _inject(path, line: bytes):
    """Put ``line`` in the header just before ``ElementDataFile = LOCAL`` (the probe's 350-byte file)."""
    data = path.read_bytes()
    i = data.index(b"ElementDataFile = LOCAL")
    path.write_bytes(data[:i] + line + b"\n" + data[i:])
    return path


def _refused(code, path, name, timeout=10.0) -> IngestError:
    """read_field in a thread: it must finish (not block on a FIFO/device) and raise ``code``."""
    out = {}

    def run():
        try:
            read_field(path, name, 1 << 24)
        except IngestError as exc:
            out["exc"] = exc
        except BaseException as exc:  # noqa: BLE001 - reported below
            out["other"] = exc
    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), f"read_field blocked on {name}"
    assert "exc" in out, out
    assert out["exc"].code == code, (out["exc"].code, out["exc"].message)
    assert 400 <= http_status(out["exc"]) < 500
    return out["exc"]


def _nobody_reads(fifo) -> None:
    """A FIFO with no reader refuses a non-blocking writer (ENXIO): nobody kept it open."""
    with pytest.raises(OSError):
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))


def test_the_probe_file_really_reads_the_server_file_with_itk(tmp_path):
    """The attack as filed: ITK's MetaIO takes the first ElementDataFile line, colon separator."""
    raw = _secret_raw(tmp_path)
    p = _inject(_mha(tmp_path / "f.mha", np.zeros_like(SECRET)), f"ElementDataFile : {raw}".encode())
    np.testing.assert_array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(p))), SECRET)
    e = _refused("external_data", p, "f.mha")
    assert str(raw) in e.message and "LOCAL" in e.message


@pytest.mark.parametrize("line", [
    "ElementDataFile : {raw}", "ElementDataFile={raw}", "elementdatafile = {raw}", "ELEMENTDATAFILE:{raw}",
    "  ElementDataFile  =  {raw}  ", "Element_Data_File = {raw}", "Element DataFile = {raw}",
    "ElementDataFile = LIST", "ElementDataFile = slice%03d.raw 1 10 1", "ElementDataFile : {fifo}",
    "ElementDataFile = /dev/zero", "ElementDataFile = /dev/ptmx", "ElementDataFile =", "ElementDataFile\t: {raw}",
])
def test_mha_header_pointing_elsewhere_is_refused(tmp_path, line):
    raw = _secret_raw(tmp_path)
    fifo = tmp_path / "server.fifo"
    os.mkfifo(fifo)
    for name in ("f.mha", "f.mhd"):
        p = _inject(_mha(tmp_path / name, np.zeros_like(SECRET)), line.format(raw=raw, fifo=fifo).encode())
        _refused("external_data", p, name)
    _nobody_reads(fifo)


def test_mhd_with_detached_raw_as_itk_writes_it_is_refused(tmp_path):
    p = tmp_path / "f.mhd"
    sitk.WriteImage(GRID.to_sitk(SECRET, is_vector=True), str(p))  # f.mhd + f.raw
    assert (tmp_path / "f.raw").exists()
    e = _refused("external_data", p, "f.mhd")
    assert "single .mha" in e.hint


@pytest.mark.parametrize("line", ["data file: {raw}", "datafile: {raw}", "DATA FILE: {raw}", "Data_File: {raw}",
                                  "data file: LIST", "data file: {fifo}", "datafile = /dev/zero"])
def test_nrrd_detached_data_is_refused(tmp_path, line):
    raw = _secret_raw(tmp_path)
    fifo = tmp_path / "server.fifo"
    os.mkfifo(fifo)
    src = tmp_path / "src.nrrd"
    sitk.WriteImage(GRID.to_sitk(np.zeros_like(SECRET), is_vector=True), str(src))
    head, _, data = src.read_bytes().partition(b"\n\n")
    for name in ("f.nrrd", "f.nhdr"):
        p = tmp_path / name
        p.write_bytes(head + b"\n" + line.format(raw=raw, fifo=fifo).encode() + b"\n\n" + data)
        _refused("external_data", p, name)
    _nobody_reads(fifo)


def test_nrrd_key_value_pair_is_not_a_data_file(tmp_path):
    """``key:=value`` is a free-form pair, never a field: a pair named 'data file' reads nothing."""
    src = tmp_path / "f.nrrd"
    sitk.WriteImage(GRID.to_sitk(SECRET, is_vector=True), str(src))
    head, _, data = src.read_bytes().partition(b"\n\n")
    src.write_bytes(head + b"\ndata file:=/etc/passwd\n\n" + data)
    np.testing.assert_array_equal(read_field(src, "f.nrrd").values, SECRET)


@pytest.mark.parametrize("name", ["f.mha", "f.nrrd", "f.nii.gz", "f.h5", "f.npy", "f.npz"])
def test_upload_path_that_is_a_fifo_device_or_symlink_is_refused(tmp_path, name):
    fifo = tmp_path / ("fifo-" + name)
    os.mkfifo(fifo)
    _refused("not_a_file", fifo, name)
    _nobody_reads(fifo)
    _refused("not_a_file", "/dev/zero", name)
    link = tmp_path / ("link-" + name)
    target = _mha(tmp_path / "real.mha")
    link.symlink_to(target)
    _refused("not_a_file", link, name)


@pytest.mark.parametrize("edit,code", [
    (lambda h: h.replace(b"NDims = 3", b"NDims = 3\nNDims = 3"), "corrupt_file"),
    (lambda h: h.replace(b"ElementType = MET_FLOAT", b"ElementType = MET_FLOAT\nelement_type : MET_DOUBLE"),
     "corrupt_file"),
    (lambda h: h.replace(b"BinaryData = True", b"BinaryData = False"), "unsupported_encoding"),
    (lambda h: h.replace(b"NDims = 3", b"NDims = 3\nHeaderSize = -1"), "unsupported_encoding"),
    (lambda h: h.replace(b"NDims = 3", b"NDims = 3\nno separator here"), "corrupt_file"),
    (lambda h: h.replace(b"ObjectType = Image", b"ObjectType = Tube"), "corrupt_file"),
    (lambda h: h.replace(b"DimSize = 6 5 4", b"DimSize = 6 5"), "corrupt_file"),
    (lambda h: h.replace(b"DimSize = 6 5 4", b"DimSize = 6 5 -4"), "corrupt_file"),
    (lambda h: h.replace(b"ElementSpacing = 1.5 2 2.5", b"ElementSpacing = 1.5 nan 2.5"), "corrupt_file"),
    (lambda h: h.replace(b"ElementSpacing = 1.5 2 2.5", b"ElementSpacing = 1.5 0 2.5"), "bad_geometry"),
    (lambda h: h.replace(b"ElementType = MET_FLOAT", b"ElementType = MET_SHORT"), "bad_dtype"),
    (lambda h: h.replace(b"ElementNumberOfChannels = 3", b"ElementNumberOfChannels = 2"), "bad_components"),
])
def test_malformed_mha_headers(tmp_path, edit, code):
    p = _mha(tmp_path / "f.mha")
    head, sep, data = p.read_bytes().partition(b"ElementDataFile = LOCAL\n")
    p.write_bytes(edit(head) + sep + data)
    _refused(code, p, "f.mha")


def test_itk_child_is_stopped_at_its_time_and_memory_limits():
    from service.ingest import itk_sandbox

    itk_sandbox.stop()  # a cold child: importing ITK alone takes longer than 10 ms
    with pytest.raises(IngestError) as e:
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI", timeout_s=0.01)
    assert e.value.code == "read_timeout" and http_status(e.value) == 422
    with pytest.raises(IngestError) as e:  # 64 MiB of address space: the child cannot even load ITK
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI", mem_bytes=64 << 20)
    assert e.value.code == "corrupt_file"
    with pytest.raises(IngestError) as e:
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI")
    assert e.value.code == "corrupt_file" and "t.nii" in e.value.message
    pid = itk_sandbox.child_pid()  # the child outlives a refused header ...
    with pytest.raises(IngestError):
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI")
    assert pid is not None and itk_sandbox.child_pid() == pid
    os.kill(pid, 9)  # ... and one that died is replaced
    with pytest.raises(IngestError) as e:
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI")
    with pytest.raises(IngestError) as e:
        itk_header_info(b"\0" * 352, ".nii", "t.nii", "NIfTI")
    assert e.value.code == "corrupt_file" and itk_sandbox.child_pid() not in (None, pid)
