"""Reading and validating uploaded displacement fields into the canonical form.

One module per format family (:mod:`.nifti`, :mod:`.metaimage`, :mod:`.nrrd`, :mod:`.hdf5`,
:mod:`.numpy_files`), picked by suffix from :data:`.readers.READERS`. Every problem raises
:class:`IngestError` with a machine-readable code, a message that names the file and the
problem, and a hint; the API layer maps codes to HTTP statuses.

Safety: only regular files are opened (no symlink, FIFO or device). Every reader checks the
*declared* size (dims x components x bytes) against a byte limit before it decompresses
anything and reads exactly that many bytes into a preallocated array, so a header that lies
cannot make it allocate more. Files that point at other files (MetaImage ``ElementDataFile``
other than LOCAL, NRRD ``data file``, HDF5 links, external or virtual datasets) are refused.
All data is decoded in Python/numpy; ITK only ever sees a NIfTI-1 header, as bytes, in a
child process with a time and memory limit (:mod:`.itk_sandbox`).
"""
from solver.conversions import half_resolution_grid

from .errors import IngestError
from .raw import RawField
from .readers import DEFAULT_MAX_BYTES, READERS, SUFFIXES, detect_format, read_field, suffix_of
from .submission import (CONVENTIONS, FRAMES, LIMIT_FACTOR, UNITS, Declared, canonicalize, check_raw,
                         default_max_bytes, load_submission, source_grid, validate_submission)

__all__ = ["CONVENTIONS", "DEFAULT_MAX_BYTES", "FRAMES", "LIMIT_FACTOR", "READERS", "SUFFIXES", "UNITS", "Declared",
           "IngestError", "RawField", "canonicalize", "check_raw", "default_max_bytes", "detect_format",
           "half_resolution_grid", "load_submission", "read_field", "source_grid", "suffix_of",
           "validate_submission"]
