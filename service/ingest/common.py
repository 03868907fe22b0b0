"""Checks shared by every reader: regular files only, declared size before allocation, float dtype,
exact-size reads that a lying header cannot stretch."""
from __future__ import annotations

import os
import stat
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .errors import IngestError, corrupt

MAX_HEADER_BYTES = 1 << 20  # NIfTI extensions, MHA/NRRD header text
READ_CHUNK = 16 << 20


def open_regular(path: Path, filename: str):
    """Open ``path`` for reading only if it is a regular file (not a symlink, FIFO, device or socket).

    O_NOFOLLOW refuses a symlink, O_NONBLOCK keeps a FIFO from blocking the open, and the type is
    checked on the opened descriptor, so nothing can be swapped in between. Returns a binary file."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise IngestError("not_a_file", f"{filename} cannot be opened as a regular file ({exc.strerror})",
                          "upload the field as an ordinary file") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise IngestError("not_a_file", f"{filename} is not a regular file (a device, FIFO or socket)",
                          "upload the field as an ordinary file")
    return os.fdopen(fd, "rb")


def check_declared_size(filename: str, shape, itemsize: int, max_bytes: int) -> int:
    """Bytes of an array of ``shape`` x ``itemsize``; ``too_large`` over ``max_bytes``, before any allocation."""
    if any(int(s) < 0 for s in shape):
        raise corrupt(filename, "field", f"negative dimension in {tuple(shape)}")
    n = int(np.prod([int(s) for s in shape], dtype=object)) * int(itemsize)
    if n > max_bytes:
        raise IngestError("too_large", f"{filename} declares an array of shape {tuple(int(s) for s in shape)} x "
                          f"{itemsize} bytes = {n / 1e6:.1f} MB, over the limit of {max_bytes / 1e6:.1f} MB "
                          "for this case", "upload a float32 field on the case grid (Z, Y, X, 3)")
    return n


def too_large_member(filename: str, what: str, nbytes: int, max_bytes: int) -> IngestError:
    """``too_large`` for a compressed member whose declared uncompressed size is over the limit."""
    return IngestError("too_large", f"{filename}: {what} declares {nbytes / 1e6:.1f} MB uncompressed, over the "
                       f"limit of {max_bytes / 1e6:.1f} MB for this case",
                       "upload a float32 field on the case grid (Z, Y, X, 3)")


def check_float(filename: str, dtype) -> None:
    """``bad_dtype`` unless float32 or float64."""
    if np.dtype(dtype).kind != "f" or np.dtype(dtype).itemsize not in (4, 8):
        raise IngestError("bad_dtype", f"{filename} has dtype {np.dtype(dtype)}; displacements must be float32 "
                          "or float64", "cast the field to float32 before saving")


def bad_components(filename: str, what: str) -> IngestError:
    """``bad_components``: not a 3-D image with 3 components per voxel."""
    return IngestError("bad_components", f"{filename} is {what}; a displacement field is a 3-D image with 3 "
                       "components", "write a vector image (SimpleITK.GetImageFromArray(field, isVector=True))")


def read_exact(stream, nbytes: int, dtype, filename: str, what: str) -> np.ndarray:
    """Read exactly ``nbytes`` from a (possibly decompressing) stream into a new 1-D array of ``dtype``."""
    buf = np.empty(nbytes, dtype=np.uint8)
    view = memoryview(buf)
    got = 0
    try:
        while got < nbytes:
            n = stream.readinto(view[got:got + READ_CHUNK])
            if not n:
                break
            got += n
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ValueError) as exc:  # zlib/gzip/bz2/zip errors
        raise corrupt(filename, what, exc) from exc
    if got < nbytes:
        raise corrupt(filename, what, f"data ends after {got} of {nbytes} bytes")
    return buf.view(dtype)
