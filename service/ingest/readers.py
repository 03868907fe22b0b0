"""The table of readers by file-name suffix, and :func:`read_field`, which picks one."""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

from .errors import IngestError
from .hdf5 import read_hdf5
from .metaimage import read_metaimage
from .nifti import read_nifti
from .nrrd import read_nrrd
from .numpy_files import read_npy, read_npz
from .raw import RawField

DEFAULT_MAX_BYTES = 2 * 1024**3  # read_field's limit when the caller gives none and no grid is known


@dataclass(frozen=True)
class Reader:
    format: str
    read: Callable[[Path, str, int], RawField]  # (stored path, uploaded name, byte limit) -> RawField


# Longest suffix first, so .nii.gz wins over .nii-less matches.
READERS: dict[str, Reader] = {
    ".nii.gz": Reader("nifti", read_nifti), ".nii": Reader("nifti", read_nifti),
    ".mha": Reader("mha", read_metaimage), ".mhd": Reader("mha", read_metaimage),
    ".nrrd": Reader("nrrd", partial(read_nrrd, fmt="nrrd")), ".nhdr": Reader("nrrd", partial(read_nrrd, fmt="nrrd")),
    ".h5": Reader("hdf5", read_hdf5), ".hdf5": Reader("hdf5", read_hdf5),
    ".npz": Reader("npz", read_npz), ".npy": Reader("npy", read_npy),
}
SUFFIXES = tuple(sorted(READERS, key=len, reverse=True))


def suffix_of(filename: str) -> str:
    """The reader suffix ``filename`` ends with (any case), or ''."""
    name = filename.lower()
    return next((s for s in SUFFIXES if name.endswith(s)), "")


def detect_format(filename: str) -> str:
    """Format name from the uploaded file name; ``unknown_format`` otherwise."""
    suffix = suffix_of(filename)
    if not suffix:
        raise IngestError("unknown_format", f"cannot tell the format of {filename!r} from its name",
                          "name the file .nii.gz, .nii, .mha, .mhd, .nrrd, .h5, .npz or .npy")
    return READERS[suffix].format


def read_field(path: Path, filename: str, max_bytes: int | None = None) -> RawField:
    """Read one uploaded file (stored at ``path``, uploaded as ``filename``). Raises IngestError."""
    detect_format(filename)
    limit = DEFAULT_MAX_BYTES if max_bytes is None else int(max_bytes)
    return READERS[suffix_of(filename)].read(Path(path), filename, limit)
