"""Ingest of every upload format, written by the real tool or library, and every refusal."""
import gzip
import io
import os
import shutil
import zipfile

import h5py
import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk

from service.api.errors import http_status
from service.ingest import (Declared, IngestError, default_max_bytes, half_resolution_grid, load_submission,
                            read_field, validate_submission)
from solver.fields import mm_to_voxel
from solver.grid import Grid

# A grid with a permuted, flipped direction so that every geometry conversion matters.
GRID = Grid(size=(12, 10, 8), spacing=(1.5, 2.0, 2.5), origin=(10.0, -20.0, 30.0),
            direction=(0, 1, 0, 1, 0, 0, 0, 0, -1))
A = np.array([[0.02, -0.01, 0.005], [0.01, -0.015, 0.0], [0.0, 0.008, 0.01]])
T = np.array([1.0, -0.5, 0.8])


def affine_field(grid: Grid) -> np.ndarray:
    return grid.voxel_centers() @ A.T + T


FIELD = affine_field(GRID)
LPS = Declared()


def write_sitk(path, field, grid, compress=False):
    sitk.WriteImage(grid.to_sitk(field.astype(np.float32), is_vector=True), str(path), compress)
    return path


def ras_affine(grid: Grid) -> np.ndarray:
    """NIfTI affine (RAS) of an LPS grid, as ITK writes it."""
    aff = np.eye(4)
    aff[:3, :3] = grid.index_to_physical_matrix
    aff[:3, 3] = grid.origin
    return np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff


def write_nibabel(path, field, grid):
    """X x Y x Z x 3, as nibabel / VoxelMorph / Learn2Reg write it."""
    nib.save(nib.Nifti1Image(np.ascontiguousarray(field.transpose(2, 1, 0, 3), dtype=np.float32),
                             ras_affine(grid)), str(path))
    return path


def load(path, grid=GRID, declared=LPS, name=None, **kw):
    return load_submission(path, name or os.path.basename(path), grid, declared, **kw)


def raises(code, fn, *args, **kw) -> IngestError:
    with pytest.raises(IngestError) as info:
        fn(*args, **kw)
    assert info.value.code == code, (info.value.code, info.value.message)
    return info.value


# -- round trips ---------------------------------------------------------------

@pytest.mark.parametrize("name", ["disp.nii.gz", "disp.nii"])
def test_nifti_vector_as_simpleitk_writes_it(tmp_path, name):
    p = write_sitk(tmp_path / name, FIELD, GRID)
    hdr = nib.load(str(p)).header  # what SimpleITK really writes
    assert list(hdr["dim"][:6]) == [5, 12, 10, 8, 1, 3] and int(hdr["intent_code"]) == 1007
    raw = read_field(p, name)
    assert raw.grid.mismatch(GRID) == []
    np.testing.assert_array_equal(raw.values, sitk.GetArrayFromImage(sitk.ReadImage(str(p))))
    np.testing.assert_allclose(load(p), FIELD, atol=1e-5)  # LPS components kept as ITK stores them


def test_nifti_4d_as_nibabel_writes_it(tmp_path):
    p = write_nibabel(tmp_path / "disp.nii.gz", FIELD, GRID)
    img = sitk.ReadImage(str(p))  # SimpleITK sees a 4-D scalar image, not a vector field
    assert img.GetDimension() == 4 and img.GetNumberOfComponentsPerPixel() == 1
    raw = read_field(p, "disp.nii.gz")
    assert raw.grid.mismatch(GRID) == []  # RAS affine -> LPS grid, as ITK does
    np.testing.assert_allclose(load(p), FIELD, atol=1e-5)


def test_nifti2_as_nibabel_writes_it(tmp_path):
    p = tmp_path / "disp.nii"
    nib.save(nib.Nifti2Image(np.ascontiguousarray(FIELD.transpose(2, 1, 0, 3), dtype=np.float32),
                             ras_affine(GRID)), str(p))
    assert read_field(p, "disp.nii").grid.mismatch(GRID) == []
    np.testing.assert_allclose(load(p), FIELD, atol=1e-5)


def test_nifti_ras_components_only_when_declared(tmp_path):
    ras = FIELD * np.array([-1.0, -1.0, 1.0])
    p = write_nibabel(tmp_path / "ras.nii.gz", ras, GRID)
    np.testing.assert_allclose(load(p, declared=Declared(frame="ras")), FIELD, atol=1e-5)
    np.testing.assert_allclose(load(p), ras, atol=1e-5)  # never guessed


@pytest.mark.parametrize("name,compress", [("deformationField.mha", False), ("f.mha", True), ("f.nrrd", False),
                                           ("f.nrrd", True), ("f.mhd", False)])
def test_sitk_vector_formats(tmp_path, name, compress):
    if name.endswith(".mhd"):  # an upload is one file: a .mhd header with its data attached (LOCAL)
        p = write_sitk(tmp_path / "f.mha", FIELD, GRID, compress).rename(tmp_path / name)
    else:
        p = write_sitk(tmp_path / name, FIELD, GRID, compress)
    raw = read_field(p, name)
    assert raw.grid.mismatch(GRID) == []
    np.testing.assert_allclose(load(p), FIELD, atol=1e-5)


def test_mhd_with_separate_raw_is_refused(tmp_path):
    p = tmp_path / "f.mhd"
    sitk.WriteImage(GRID.to_sitk(FIELD.astype(np.float32)), str(p))  # writes f.mhd + f.raw
    text = p.read_text()
    assert "ElementDataFile = f.raw" in text
    p.write_text(text.replace("ElementDataFile = f.raw", "ElementDataFile = /etc/passwd"))
    e = raises("external_data", load, p)
    assert "f.mhd" in e.message and "/etc/passwd" in e.message


def test_detached_nrrd_is_refused(tmp_path):
    p = write_sitk(tmp_path / "f.nrrd", FIELD, GRID)
    head, _, _ = p.read_bytes().partition(b"\n\n")
    q = tmp_path / "f.nhdr"
    q.write_bytes(head + b"\ndata file: /etc/passwd\n\n")
    raises("external_data", load, q)


def test_hdf5_with_and_without_geometry(tmp_path):
    p = tmp_path / "f.h5"
    with h5py.File(p, "w") as f:
        f.create_dataset("displacement", data=FIELD.astype(np.float32), compression="gzip")
    np.testing.assert_allclose(load(p), FIELD, atol=1e-5)
    with h5py.File(p, "a") as f:
        ds = f["displacement"]
        ds.attrs["spacing"], ds.attrs["origin"], ds.attrs["direction"] = GRID.spacing, GRID.origin, GRID.direction
    assert read_field(p, "f.h5").grid.mismatch(GRID) == []
    with h5py.File(p, "a") as f:
        f["displacement"].attrs["origin"] = (0.0, 0.0, 0.0)
    e = raises("wrong_grid", load, p)
    assert "f.h5" in e.message and "expected (10, -20, 30)" in e.message


def test_npy_and_npz(tmp_path):
    np.save(tmp_path / "f.npy", FIELD.astype(np.float32))
    np.testing.assert_allclose(load(tmp_path / "f.npy"), FIELD, atol=1e-5)
    np.save(tmp_path / "fortran.npy", np.asfortranarray(FIELD))
    np.testing.assert_array_equal(load(tmp_path / "fortran.npy"), FIELD)
    np.savez_compressed(tmp_path / "f.npz", displacement=FIELD.astype(np.float32), other=np.zeros(3))
    np.testing.assert_allclose(load(tmp_path / "f.npz"), FIELD, atol=1e-5)
    np.savez(tmp_path / "single.npz", FIELD)
    np.testing.assert_array_equal(load(tmp_path / "single.npz"), FIELD)
    np.savez(tmp_path / "two.npz", a=FIELD, b=FIELD)
    raises("missing_array", load, tmp_path / "two.npz")


def test_server_side_name_without_extension(tmp_path):
    """The service stores uploads under its own names; the client's filename picks the format."""
    src = write_sitk(tmp_path / "disp.nii.gz", FIELD, GRID)
    stored = tmp_path / "3f2a9c"
    shutil.copy(src, stored)
    np.testing.assert_allclose(load(stored, name="disp.nii.gz"), FIELD, atol=1e-5)


# -- refusals ------------------------------------------------------------------

def test_pickles_refused(tmp_path):
    obj = np.empty(2, dtype=object)
    obj[0], obj[1] = FIELD, "x"
    np.save(tmp_path / "p.npy", obj, allow_pickle=True)
    e = raises("pickle_refused", load, tmp_path / "p.npy")
    assert "p.npy" in e.message
    np.savez(tmp_path / "p.npz", displacement=obj)
    raises("pickle_refused", load, tmp_path / "p.npz")


def _h5_with(tmp_path, build):
    p = tmp_path / "trick.h5"
    with h5py.File(p, "w") as f:
        build(f)
    return p


def test_hdf5_external_link_refused(tmp_path):
    with h5py.File(tmp_path / "server.h5", "w") as g:
        g["secret"] = FIELD
    p = _h5_with(tmp_path, lambda f: f.__setitem__("displacement", h5py.ExternalLink("server.h5", "/secret")))
    e = raises("hdf5_external_refused", load, p)
    assert "server.h5" in e.message


def test_hdf5_soft_link_refused(tmp_path):
    def build(f):
        f["data"] = FIELD
        f["displacement"] = h5py.SoftLink("/data")
    raises("hdf5_link_refused", load, _h5_with(tmp_path, build))


def test_hdf5_external_storage_refused(tmp_path):
    raw = tmp_path / "server.raw"
    FIELD.astype(np.float32).tofile(raw)
    p = _h5_with(tmp_path, lambda f: f.create_dataset("displacement", shape=FIELD.shape, dtype=np.float32,
                                                      external=[(str(raw), 0, h5py.h5f.UNLIMITED)]))
    with h5py.File(p) as f:  # the crafted file really reads the server file
        np.testing.assert_allclose(f["displacement"][()], FIELD, atol=1e-5)
    raises("hdf5_external_refused", load, p)


def test_hdf5_virtual_dataset_refused(tmp_path):
    with h5py.File(tmp_path / "server.h5", "w") as g:
        g["secret"] = FIELD

    def build(f):
        layout = h5py.VirtualLayout(shape=FIELD.shape, dtype=np.float64)
        layout[...] = h5py.VirtualSource(str(tmp_path / "server.h5"), "secret", shape=FIELD.shape)
        f.create_virtual_dataset("displacement", layout)
    p = _h5_with(tmp_path, build)
    raises("hdf5_virtual_refused", load, p)


def test_hdf5_group_refused(tmp_path):
    p = _h5_with(tmp_path, lambda f: f.create_group("displacement").create_dataset("x", data=FIELD))
    raises("missing_array", load, p)


# -- validation ----------------------------------------------------------------

@pytest.mark.parametrize("change,needle", [
    ({"spacing": (1.5, 2.0, 3.0)}, "spacing is (1.5, 2, 3) mm, expected (1.5, 2, 2.5) mm"),
    ({"origin": (10.0, -20.0, 31.0)}, "origin is (10, -20, 31) mm, expected (10, -20, 30) mm"),
    ({"direction": (1, 0, 0, 0, 1, 0, 0, 0, 1)}, "expected (0, 1, 0, 1, 0, 0, 0, 0, -1)"),
])
def test_wrong_geometry_names_file_and_expected(tmp_path, change, needle):
    g = Grid(**{**GRID.to_dict(), **change})
    p = write_sitk(tmp_path / "moving_to_fixed.nii.gz", FIELD, g)
    e = raises("wrong_grid", load, p)
    assert http_status(e) == 422 and "moving_to_fixed.nii.gz" in e.message and needle in e.message


def test_wrong_shape_names_expected(tmp_path):
    np.save(tmp_path / "f.npy", np.zeros((8, 10, 11, 3), np.float32))
    e = raises("wrong_grid", load, tmp_path / "f.npy")
    assert "f.npy" in e.message and "(8, 10, 11)" in e.message and "expected (8, 10, 12)" in e.message


def test_components_dtype_nonfinite(tmp_path):
    np.save(tmp_path / "two.npy", np.zeros(GRID.shape + (2,), np.float32))
    assert "two.npy" in raises("bad_components", load, tmp_path / "two.npy").message
    p = tmp_path / "scalar.nii.gz"
    sitk.WriteImage(GRID.to_sitk(np.zeros(GRID.shape, np.float32)), str(p))
    raises("bad_components", load, p)
    np.save(tmp_path / "int.npy", np.zeros(GRID.shape + (3,), np.int16))
    raises("bad_dtype", load, tmp_path / "int.npy")
    sitk.WriteImage(GRID.to_sitk(np.zeros(GRID.shape + (3,), np.int16), is_vector=True), str(tmp_path / "i.mha"))
    raises("bad_dtype", load, tmp_path / "i.mha")
    bad = FIELD.copy()
    bad[2, 3, 4, 1] = np.nan
    write_sitk(tmp_path / "nan.mha", bad, GRID)
    assert "nan.mha" in raises("non_finite", load, tmp_path / "nan.mha").message
    bad[2, 3, 4, 1] = np.inf
    np.save(tmp_path / "inf.npy", bad)
    raises("non_finite", load, tmp_path / "inf.npy")


def test_unknown_format_is_415(tmp_path):
    (tmp_path / "f.txt").write_text("hello")
    assert http_status(raises("unknown_format", load, tmp_path / "f.txt")) == 415


@pytest.mark.parametrize("name,writer", [
    ("f.nii.gz", "sitk"), ("f.nii", "sitk"), ("f.mha", "sitk"), ("fc.mha", "sitkc"), ("f.nrrd", "sitk"),
    ("f.h5", "h5"), ("f.npy", "npy"), ("f.npz", "npz")])
def test_truncated_files(tmp_path, name, writer):
    p = tmp_path / name
    if writer.startswith("sitk"):
        write_sitk(p, FIELD, GRID, writer == "sitkc")
    elif writer == "h5":
        with h5py.File(p, "w") as f:
            f["displacement"] = FIELD
    elif writer == "npy":
        np.save(p, FIELD)
    else:
        np.savez_compressed(p, displacement=FIELD)
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * 0.7)])
    e = raises("corrupt_file", load, p)
    assert name in e.message and http_status(e) == 422


def test_garbage_files(tmp_path):
    rng = np.random.default_rng(1)
    for name in ("g.nii.gz", "g.nii", "g.mha", "g.nrrd", "g.h5", "g.npy", "g.npz"):
        p = tmp_path / name
        p.write_bytes(rng.bytes(5000))
        raises("corrupt_file", load, p)


# -- decompression bombs: refused from the declared size, before decompressing -----

def _nifti_header(shape, dtype=np.float32) -> bytes:
    h = nib.Nifti1Header()
    h.set_data_shape(shape)
    h.set_data_dtype(dtype)
    h["vox_offset"] = 352
    h["magic"] = b"n+1"
    return h.binaryblock + b"\0\0\0\0"


def test_nifti_bomb_refused_from_header(tmp_path):
    p = tmp_path / "bomb.nii.gz"
    with gzip.open(p, "wb") as f:  # 1e12 voxels declared, only a few zero bytes present
        f.write(_nifti_header((10000, 10000, 10000, 1, 3)) + bytes(1 << 16))
    e = raises("too_large", load, p)
    assert http_status(e) == 413 and "bomb.nii.gz" in e.message


def test_nifti_lying_header_reads_only_declared_bytes(tmp_path):
    p = tmp_path / "lies.nii.gz"
    data = np.ascontiguousarray(FIELD.astype(np.float32).transpose(3, 0, 1, 2)).tobytes()  # (3,Z,Y,X) C = Fortran XYZ1C
    with gzip.open(p, "wb") as f:
        f.write(_nifti_header((12, 10, 8, 1, 3)) + data + bytes(64 << 20))  # 64 MB of trailing zeros
    raw = read_field(p, "lies.nii.gz", max_bytes=default_max_bytes(GRID))
    np.testing.assert_allclose(raw.values, FIELD, atol=1e-5)


def test_mha_bomb_refused_from_header(tmp_path):
    p = write_sitk(tmp_path / "bomb.mha", FIELD, GRID, True)
    data = p.read_bytes().replace(b"DimSize = 12 10 8", b"DimSize = 4000 4000 4000")
    p.write_bytes(data)
    assert http_status(raises("too_large", load, p)) == 413


def test_mha_lying_compressed_size_refused(tmp_path):
    import re

    p = write_sitk(tmp_path / "lie.mha", FIELD, GRID, True)
    p.write_bytes(re.sub(rb"CompressedDataSize = \d+", b"CompressedDataSize = 900000000000", p.read_bytes()))
    assert "lie.mha" in raises("corrupt_file", load, p).message


def test_npy_bomb_refused_from_header(tmp_path):
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False,
                                               "shape": (100000, 1000, 1000, 3)})
    (tmp_path / "bomb.npy").write_bytes(buf.getvalue())
    assert http_status(raises("too_large", load, tmp_path / "bomb.npy")) == 413


def test_npz_zip_bomb_refused_from_member_size(tmp_path):
    p = tmp_path / "bomb.npz"
    np.savez_compressed(p, displacement=np.zeros((64, 64, 64, 3), np.float32))  # 3 MB -> ~3 kB
    assert p.stat().st_size < 100_000
    with zipfile.ZipFile(p) as z:
        assert z.infolist()[0].file_size > default_max_bytes(GRID)
    assert http_status(raises("too_large", load, p)) == 413


def test_hdf5_bomb_refused_from_shape(tmp_path):
    p = _h5_with(tmp_path, lambda f: f.create_dataset("displacement", shape=(1000, 1000, 1000, 3),
                                                      dtype=np.float32, chunks=(8, 8, 8, 3), compression="gzip"))
    assert http_status(raises("too_large", load, p)) == 413


# -- declared conversions ----------------------------------------------------------

def test_voxel_units(tmp_path):
    np.save(tmp_path / "vox.npy", mm_to_voxel(FIELD, GRID))
    np.testing.assert_allclose(load(tmp_path / "vox.npy", declared=Declared(units="voxel")), FIELD, atol=1e-12)
    raises("bad_declaration", Declared, units="voxel", frame="ras")
    raises("bad_declaration", Declared, convention="sideways")


@pytest.mark.parametrize("size", [(12, 10, 8), (13, 11, 9)])
@pytest.mark.parametrize("rounding", ["ceil", "floor"])
def test_half_resolution_npy_is_upsampled_exactly_for_affine(tmp_path, size, rounding):
    grid = Grid(**{**GRID.to_dict(), "size": size})
    half = tuple((n + 1) // 2 if rounding == "ceil" else n // 2 for n in grid.shape)
    coarse = half_resolution_grid(grid, half)
    # corner-aligned, as scipy.ndimage.zoom(., 2) places the samples: the same box, every other voxel for odd n + ceil
    np.testing.assert_allclose(np.asarray(coarse.bounds()), np.asarray(grid.bounds()), atol=1e-9)
    if rounding == "ceil" and size[0] % 2:
        assert coarse.spacing == tuple(2 * s for s in grid.spacing)
    from scipy.ndimage import zoom
    comp = np.random.default_rng(0).normal(size=half)
    up = zoom(comp, [n / m for n, m in zip(grid.shape, half)], order=1, grid_mode=False)
    via_grid = load_plain_resample(comp, coarse, grid)
    np.testing.assert_allclose(via_grid, up, atol=1e-6)
    np.save(tmp_path / "half.npy", affine_field(coarse).astype(np.float64))
    out = load(tmp_path / "half.npy", grid)
    exact = affine_field(grid)
    # Trilinear is exact for an affine field inside the coarse grid's hull (outside it is clamped).
    inside = np.all((np.abs(coarse.physical_to_index(grid.voxel_centers()) - (np.asarray(coarse.size) - 1) / 2)
                     <= (np.asarray(coarse.size) - 1) / 2 + 1e-9), axis=-1)
    assert inside[1:-1, 1:-1, 1:-1].all()
    np.testing.assert_allclose(out[inside], exact[inside], atol=1e-10)
    # Voxel units are case-grid voxels, as in Learn2Reg (zoom(disp, 2) without rescaling): 1 is 1 case voxel.
    np.save(tmp_path / "halfvox.npy", mm_to_voxel(affine_field(coarse), grid))
    out = load(tmp_path / "halfvox.npy", grid, Declared(units="voxel"))
    np.testing.assert_allclose(out[inside], exact[inside], atol=1e-10)
    np.save(tmp_path / "one.npy", np.broadcast_to([1.0, 0.0, 0.0], half + (3,)))
    one = load(tmp_path / "one.npy", grid, Declared(units="voxel"))
    np.testing.assert_allclose(one, np.broadcast_to(grid.index_to_physical_matrix[:, 0], one.shape))


def load_plain_resample(comp, coarse, grid):
    from solver.fields import resample_field
    f = np.zeros(comp.shape + (3,))
    f[..., 0] = comp
    return resample_field(f, coarse, grid, order=1)[..., 0]


def test_half_resolution_nifti_uses_its_own_grid(tmp_path):
    grid = Grid(**{**GRID.to_dict(), "size": (13, 11, 9)})
    coarse = Grid(size=(7, 6, 5), spacing=tuple(2 * s for s in grid.spacing), origin=grid.origin,
                  direction=grid.direction)  # the every-other-voxel grid, written by the tool itself
    p = write_nibabel(tmp_path / "half.nii.gz", affine_field(coarse), coarse)
    np.testing.assert_allclose(load(p, grid), affine_field(grid), atol=1e-5)
    shifted = Grid(**{**coarse.to_dict(), "origin": tuple(np.add(grid.origin, (30.0, 0.0, 0.0)))})
    p = write_sitk(tmp_path / "shifted.mha", affine_field(shifted), shifted)
    e = raises("wrong_grid", load, p, grid)
    assert "shifted.mha" in e.message and "expected about" in e.message


def test_validate_submission_checks_like_load_submission(tmp_path):
    """The upload route's check raises exactly what the scorer would, without converting."""
    bad = FIELD.copy()
    bad[-1, -1, -1, 2] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    np.save(tmp_path / "short.npy", FIELD[:-2])
    np.save(tmp_path / "ok.npy", FIELD.astype(np.float32))
    for name, code in (("nan.npy", "non_finite"), ("short.npy", "wrong_grid")):
        a = raises(code, validate_submission, tmp_path / name, name, GRID)
        b = raises(code, load_submission, tmp_path / name, name, GRID, LPS)
        assert a.message == b.message
    raw = validate_submission(tmp_path / "ok.npy", "ok.npy", GRID)
    assert raw.values.dtype == np.float32 and raw.values.shape == GRID.shape + (3,)
