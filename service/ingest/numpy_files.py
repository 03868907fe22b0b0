"""NPY and NPZ uploads: no pickles, the declared shape checked before anything is read."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .common import MAX_HEADER_BYTES, check_declared_size, check_float, open_regular, read_exact, too_large_member
from .errors import IngestError, corrupt
from .raw import RawField


def read_npy_stream(stream, filename: str, max_bytes: int) -> np.ndarray:
    """One .npy array from an open binary stream (a file or an NPZ member)."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(stream)
        else:
            shape, fortran, dtype = fmt.read_array_header_2_0(stream)
    except ValueError as exc:
        raise corrupt(filename, ".npy", exc) from exc
    if dtype.hasobject:
        raise IngestError("pickle_refused", f"{filename} holds an object (pickled) array; pickles are refused",
                          "save a float32 array with numpy.save(..., allow_pickle=False)")
    n = check_declared_size(filename, shape, dtype.itemsize, max_bytes)
    check_float(filename, dtype)
    flat = read_exact(stream, n, dtype, filename, ".npy")
    return flat.reshape(shape[::-1]).transpose() if fortran else flat.reshape(shape)


def read_npy(path: Path, filename: str, max_bytes: int) -> RawField:
    """A .npy upload: (Z, Y, X, 3), no geometry."""
    with open_regular(path, filename) as f:
        return RawField(read_npy_stream(f, filename, max_bytes), None, "npy")


def _member(zf: zipfile.ZipFile, filename: str) -> zipfile.ZipInfo:
    infos = [i for i in zf.infolist() if i.filename.endswith(".npy")]
    by_name = {i.filename[:-4]: i for i in infos}
    info = by_name.get("displacement") or (infos[0] if len(infos) == 1 else None)
    if info is None:
        raise IngestError("missing_array", f"{filename} holds arrays {sorted(by_name)}; expected one named "
                          "'displacement' (or a single array)", "save with numpy.savez(path, displacement=field)")
    return info


def read_npz(path: Path, filename: str, max_bytes: int) -> RawField:
    """An .npz upload: the member 'displacement' (or the only one), no geometry."""
    with open_regular(path, filename) as f:
        try:
            zf = zipfile.ZipFile(f)
        except (zipfile.BadZipFile, OSError) as exc:
            raise corrupt(filename, ".npz", exc) from exc
        with zf:
            info = _member(zf, filename)
            if info.file_size > max_bytes + MAX_HEADER_BYTES:  # declared size, before decompressing
                raise too_large_member(filename, f"member {info.filename}", info.file_size, max_bytes)
            try:
                with zf.open(info) as member:
                    values = read_npy_stream(member, f"{filename}:{info.filename}", max_bytes)
            except (zipfile.BadZipFile, NotImplementedError, RuntimeError) as exc:
                raise corrupt(filename, ".npz", exc) from exc
    return RawField(values, None, "npz")
