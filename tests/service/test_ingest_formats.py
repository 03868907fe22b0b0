"""The MetaImage and NRRD readers (numpy, no ITK) read what ITK reads: values and geometry agree
with SimpleITK.ReadImage on files written by SimpleITK and on hand-edited variants ITK accepts."""
import numpy as np
import pytest
import SimpleITK as sitk

from service.ingest import read_field
from solver.grid import Grid

# A rotation that is not symmetric, so a transposed direction matrix cannot pass.
_c, _s = np.cos(0.3), np.sin(0.3)
ROT = np.array([[_c, -_s, 0.0], [_s, _c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
GRID = Grid(size=(7, 5, 4), spacing=(1.5, 2.0, 2.5), origin=(10.0, -20.0, 30.0), direction=ROT.ravel())
FIELD = np.random.default_rng(3).normal(size=GRID.shape + (3,))


def _write(path, field=FIELD, compress=False, dtype=np.float32):
    tmp = path.with_name("tmp" + (".mha" if path.suffix in (".mha", ".mhd") else ".nrrd"))
    sitk.WriteImage(GRID.to_sitk(field.astype(dtype), is_vector=True), str(tmp), compress)
    return tmp.rename(path)


def _same_as_itk(path, name=None):
    raw = read_field(path, name or path.name)
    img = sitk.ReadImage(str(path))
    np.testing.assert_array_equal(raw.values, sitk.GetArrayFromImage(img))
    assert raw.grid.mismatch(Grid.from_sitk(img), atol=1e-9) == []
    return raw


@pytest.mark.parametrize("name", ["f.mha", "f.mhd", "f.nrrd"])
@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_simpleitk_files_read_as_itk_reads_them(tmp_path, name, compress, dtype):
    raw = _same_as_itk(_write(tmp_path / name, compress=compress, dtype=dtype))
    assert raw.values.dtype == dtype and raw.grid.mismatch(GRID, atol=1e-9) == []


def _edit(path, old: bytes, new: bytes, data=None):
    sep = b"ElementDataFile = LOCAL\n" if path.suffix in (".mha", ".mhd") else b"\n\n"
    head, s, body = path.read_bytes().partition(sep)
    assert old in head, head
    path.write_bytes(head.replace(old, new) + s + (body if data is None else data))
    return path


def test_mha_big_endian_colon_separators_and_key_aliases(tmp_path):
    p = _write(tmp_path / "f.mha")
    be = FIELD.astype(">f4").tobytes()
    _edit(p, b"BinaryDataByteOrderMSB = False", b"ElementByteOrderMSB : True", be)
    _edit(p, b"Offset = ", b"Position : ")
    _edit(p, b"TransformMatrix = ", b"Orientation = ")
    raw = _same_as_itk(p)
    np.testing.assert_array_equal(raw.values, FIELD.astype(np.float32))


def test_nrrd_in_ras_space_is_converted_to_lps_as_itk_does(tmp_path):
    p = _write(tmp_path / "f.nrrd")
    head = p.read_bytes().partition(b"\n\n")[0]
    assert b"space: left-posterior-superior" in head
    _edit(p, b"space: left-posterior-superior", b"space: right-anterior-superior")
    raw = _same_as_itk(p)
    assert raw.grid.mismatch(GRID) != []  # the geometry really changed


def test_nrrd_with_the_component_axis_last(tmp_path):
    p = _write(tmp_path / "f.nrrd")
    head = p.read_bytes().partition(b"\n\n")[0].decode()
    lines = {ln.split(":", 1)[0]: ln for ln in head.splitlines()[1:] if ":" in ln and ":=" not in ln}
    dirs = lines["space directions"].split(": ", 1)[1].split()
    assert dirs[0] == "none"
    new = head.replace(lines["sizes"], "sizes: 7 5 4 3").replace(lines["kinds"], "kinds: domain domain domain vector")
    new = new.replace(lines["space directions"], "space directions: " + " ".join(dirs[1:] + ["none"]))
    data = np.ascontiguousarray(np.moveaxis(FIELD.astype("<f4"), -1, 0)).tobytes()
    if "gzip" in lines.get("encoding", ""):
        pytest.skip("written compressed")
    p.write_bytes(new.encode() + b"\n\n" + data)
    raw = _same_as_itk(p)
    np.testing.assert_array_equal(raw.values, FIELD.astype(np.float32))
