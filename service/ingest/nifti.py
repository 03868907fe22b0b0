"""NIfTI-1/-2 uploads (.nii, .nii.gz): data decoded here, NIfTI-1 geometry as ITK reads it.

The data (declared size checked first) is read with exactly that many bytes from the
(decompressing) stream. For NIfTI-1 the grid comes from ITK, which alone knows its sform/qform
rules; ITK gets only the 348-byte header, in a sandboxed child (:mod:`.itk_sandbox`). ITK has
no NIfTI-2 reader: there nibabel's choice of sform/qform is converted RAS -> LPS as ITK would.
"""
from __future__ import annotations

import gzip
import io
from pathlib import Path

import numpy as np

from solver.conversions import grid_from_header, grid_from_ras_affine

from .common import MAX_HEADER_BYTES, check_declared_size, check_float, open_regular, read_exact
from .errors import IngestError, corrupt
from .itk_sandbox import itk_header_info
from .raw import RawField


def _open(path: Path, filename: str):
    f = open_regular(path, filename)
    magic = f.read(2)
    f.seek(0)
    return (gzip.GzipFile(fileobj=f, mode="rb"), f, True) if magic == b"\x1f\x8b" else (f, f, False)


def _header(stream, filename: str):
    import nibabel as nib

    try:
        head = stream.read(4)
        if len(head) < 4:
            raise corrupt(filename, "NIfTI", "no header")
        sizes = {348: 348, 540: 540}
        sizeof = sizes.get(int.from_bytes(head, "little")) or sizes.get(int.from_bytes(head, "big"))
        if sizeof is None:
            raise corrupt(filename, "NIfTI", "bad header size")
        block = head + stream.read(sizeof - 4)
        klass = nib.Nifti1Header if sizeof == 348 else nib.Nifti2Header
        hdr = klass.from_fileobj(io.BytesIO(block), check=False)
    except (OSError, EOFError, ValueError) as exc:
        raise corrupt(filename, "NIfTI", exc) from exc
    if hdr["magic"].item() not in (b"n+1", b"n+2"):
        raise IngestError("corrupt_file", f"{filename} is not a single-file NIfTI (magic {hdr['magic'].item()!r})",
                          "save as one .nii or .nii.gz file (not a .hdr/.img pair)")
    return hdr, block, sizeof


def _layout(filename: str, shape) -> str:
    if len(shape) == 5 and shape[3] == 1 and shape[4] == 3:
        return "vector5d"  # ITK/SimpleITK/ANTs: X x Y x Z x 1 x 3, intent 1007
    if len(shape) == 4 and shape[3] == 3:
        return "nibabel4d"  # nibabel/VoxelMorph/Learn2Reg: X x Y x Z x 3
    raise IngestError("bad_components", f"{filename} has NIfTI dims {tuple(shape)}; a displacement field is "
                      "X x Y x Z x 1 x 3 (ITK vector, intent 1007) or X x Y x Z x 3",
                      "write the field with SimpleITK.WriteImage of a 3-component vector image")


def _skip_extensions(stream, hdr, sizeof: int, gz: bool, filename: str) -> None:
    skip = int(float(hdr["vox_offset"])) - sizeof
    if skip < 0 or skip > MAX_HEADER_BYTES:
        if skip < 0 and float(hdr["vox_offset"]) == 0 and not gz:
            skip = 0
        else:
            raise corrupt(filename, "NIfTI", f"vox_offset={float(hdr['vox_offset'])}")
    if skip and len(stream.read(skip)) < skip:
        raise corrupt(filename, "NIfTI", "file ends inside the header extensions")


def _scaled(values: np.ndarray, hdr) -> np.ndarray:
    slope, inter = float(hdr["scl_slope"]), float(hdr["scl_inter"])
    if np.isfinite(slope) and slope not in (0.0, 1.0) or np.isfinite(inter) and inter != 0.0:
        values = values * (slope if np.isfinite(slope) and slope != 0.0 else 1.0) + \
            (inter if np.isfinite(inter) else 0.0)
    return values


def _grid(hdr, block: bytes, sizeof: int, shape, filename: str):
    try:
        if sizeof == 540:
            return grid_from_ras_affine(hdr.get_best_affine(), shape[:3])
        info = itk_header_info(block + b"\0\0\0\0", ".nii", filename, "NIfTI")
        return grid_from_header(info["size"], info["spacing"], info["origin"], info["direction"])
    except ValueError as exc:
        if isinstance(exc, IngestError):
            raise
        raise IngestError("bad_geometry", f"{filename}: {exc}", "write the field with the case image's geometry") \
            from exc


def read_nifti(path: Path, filename: str, max_bytes: int) -> RawField:
    """A NIfTI upload: (Z, Y, X, 3) values (scl_slope/inter applied) and the grid ITK reads."""
    stream, raw_file, gz = _open(path, filename)
    with raw_file, stream:
        hdr, block, sizeof = _header(stream, filename)
        dim = [int(d) for d in hdr["dim"]]
        if not 1 <= dim[0] <= 7:
            raise corrupt(filename, "NIfTI", f"dim[0]={dim[0]}")
        shape = dim[1:1 + dim[0]]
        try:
            dtype = hdr.get_data_dtype()
        except Exception as exc:  # noqa: BLE001 - unknown datatype code
            raise corrupt(filename, "NIfTI", exc) from exc
        n = check_declared_size(filename, shape, dtype.itemsize, max_bytes)
        layout = _layout(filename, shape)
        check_float(filename, dtype)
        _skip_extensions(stream, hdr, sizeof, gz, filename)
        flat = read_exact(stream, n, dtype, filename, "NIfTI")
    # NIfTI data is Fortran-ordered (x fastest): as C order the shape is reversed.
    arr = flat.reshape(shape[::-1])
    values = _scaled(np.moveaxis(arr[:, 0] if layout == "vector5d" else arr, 0, -1), hdr)  # (Z, Y, X, 3)
    grid = _grid(hdr, block, sizeof, shape, filename)
    if grid.shape != values.shape[:3]:
        raise corrupt(filename, "NIfTI", f"ITK reads size {grid.size}, header dims {tuple(shape)}")
    return RawField(values, grid, "nifti")
