"""HDF5 uploads: one plain dataset 'displacement'; links, external storage and virtual datasets refused."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from solver.conversions import grid_from_header

from .common import check_declared_size, check_float, open_regular
from .errors import IngestError, corrupt
from .raw import RawField

_REFUSE = "store the field as a plain dataset 'displacement' (Z, Y, X, 3) inside the uploaded file"


def _dataset(f, filename: str):
    import h5py

    link = f.get("displacement", getlink=True)
    if link is None:
        raise IngestError("missing_array", f"{filename} has no dataset 'displacement' (found {sorted(f.keys())})",
                          _REFUSE)
    if isinstance(link, h5py.ExternalLink):
        raise IngestError("hdf5_external_refused", f"{filename}: 'displacement' is an external link to "
                          f"{link.filename}:{link.path}; links to other files are refused", _REFUSE)
    if isinstance(link, h5py.SoftLink):
        raise IngestError("hdf5_link_refused", f"{filename}: 'displacement' is a soft link to {link.path}; "
                          "links are refused", _REFUSE)
    try:
        ds = f["displacement"]
    except (KeyError, OSError) as exc:
        raise corrupt(filename, "HDF5", exc) from exc
    if not isinstance(ds, h5py.Dataset):
        raise IngestError("missing_array", f"{filename}: 'displacement' is a {type(ds).__name__}, not a dataset",
                          _REFUSE)
    if ds.is_virtual:
        raise IngestError("hdf5_virtual_refused", f"{filename}: 'displacement' is a virtual dataset mapping "
                          "other files; virtual datasets are refused", _REFUSE)
    if ds.external:
        raise IngestError("hdf5_external_refused", f"{filename}: 'displacement' keeps its data in external "
                          f"files {[e[0] for e in ds.external]}; external storage is refused", _REFUSE)
    return ds


def _grid(ds, shape, filename: str):
    if not (all(k in ds.attrs for k in ("spacing", "origin", "direction")) and len(shape) == 4):
        return None
    try:
        return grid_from_header((shape[2], shape[1], shape[0]), np.asarray(ds.attrs["spacing"], float),
                                np.asarray(ds.attrs["origin"], float),
                                np.asarray(ds.attrs["direction"], float).ravel())
    except (TypeError, ValueError) as exc:
        raise IngestError("bad_geometry", f"{filename}: unreadable grid attributes on 'displacement': {exc}",
                          "give spacing, origin (3 floats) and direction (9 floats) or none of them") from exc


def read_hdf5(path: Path, filename: str, max_bytes: int) -> RawField:
    """An HDF5 upload: dataset 'displacement' (Z, Y, X, 3), geometry from its attributes when all are given."""
    import h5py

    with open_regular(path, filename) as fh:
        try:
            f = h5py.File(fh, "r")
        except OSError as exc:
            raise corrupt(filename, "HDF5", exc) from exc
        with f:
            ds = _dataset(f, filename)
            if ds.dtype.kind not in "fiub":
                raise IngestError("bad_dtype", f"{filename}: 'displacement' has dtype {ds.dtype}; displacements "
                                  "must be float32 or float64", "cast the field to float32 before saving")
            check_declared_size(filename, ds.shape, ds.dtype.itemsize, max_bytes)
            check_float(filename, ds.dtype)
            try:
                values = ds[()]
            except (OSError, ValueError) as exc:
                raise corrupt(filename, "HDF5", exc) from exc
            grid = _grid(ds, values.shape, filename)
    return RawField(values, grid, "hdf5")
