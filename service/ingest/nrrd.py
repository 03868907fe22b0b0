"""NRRD uploads (.nrrd, and .nhdr with its data attached): header parsed here, data decoded with numpy.

Only attached data is accepted (``data file`` in any spelling is refused: it names files on the
server), with ``raw``, ``gzip`` or ``bzip2`` encoding. The non-spatial axis of size 3 (its space
direction ``none``, or a non-domain kind) holds the components; the geometry comes from ``space``,
``space directions`` and ``space origin`` (RAS and LAS spaces converted to LPS, as ITK does) or
from ``spacings`` and ``axis mins``. Component values are never changed (ITK does not either).
"""
from __future__ import annotations

import bz2
import gzip
import re
from pathlib import Path

import numpy as np

from solver.conversions import flip_geometry_to_lps, grid_from_header

from .common import bad_components, check_declared_size, check_float, open_regular, read_exact
from .errors import IngestError, corrupt, external_data
from .raw import RawField
from .text_header import iter_lines, norm_key, parse_floats, parse_ints, read_head

WHAT = "NRRD"
HINT = "save a single .nrrd file with the data attached (SimpleITK.WriteImage(img, 'field.nrrd'))"
_TYPES = {"float": "f4", "double": "f8"}
_ITEMSIZE = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
             "int": 4, "int32": 4, "uint": 4, "uint32": 4, "longlong": 8, "int64": 8, "ulonglong": 8, "uint64": 8}
_SPACES = {"leftposteriorsuperior": "lps", "lps": "lps", "rightanteriorsuperior": "ras", "ras": "ras",
           "leftanteriorsuperior": "las", "las": "las", "scannerxyz": "lps", "3drighthanded": "lps"}
_ENCODINGS = {"raw": "raw", "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2"}


def parse_header(head: bytes, filename: str) -> tuple[dict[str, str], int]:
    """(fields by normalized name, byte offset of the data). Key/value pairs (``k:=v``) and comments skipped."""
    if not head.startswith(b"NRRD"):
        raise corrupt(filename, WHAT, "missing NRRD magic")
    fields: dict[str, str] = {}
    for i, (text, end) in enumerate(iter_lines(head)):
        if i == 0 or text.startswith("#"):
            continue
        if not text.strip():
            return fields, end
        m = re.search(r"[:=]", text)
        if m is None:
            raise corrupt(filename, WHAT, f"header line {text[:60]!r} has no ':'")
        key, value = norm_key(text[:m.start()]), text[m.end():]
        if value.startswith("="):  # key:=value, a free-form pair
            continue
        if "datafile" in key:
            raise external_data(filename, f"is a detached NRRD header ({text[:200]!r})", HINT)
        if key in fields:
            raise corrupt(filename, WHAT, f"field {text[:m.start()].strip()!r} appears twice")
        fields[key] = value.strip()
    raise corrupt(filename, WHAT, "header does not end (no blank line)")


def _vectors(value: str, filename: str) -> list[np.ndarray | None]:
    out = []
    for tok in re.findall(r"\([^)]*\)|none", value, flags=re.I):
        out.append(None if tok.lower() == "none" else np.asarray(parse_floats(tok, 3, filename, WHAT,
                                                                               "space directions")))
    return out


def _range_axis(fields, dirs, ndim: int) -> int:
    if dirs is not None:
        nones = [i for i, d in enumerate(dirs) if d is None]
        if len(nones) == 1:
            return nones[0]
    kinds = fields.get("kinds", "").lower().split()
    if len(kinds) == ndim:
        other = [i for i, k in enumerate(kinds) if k not in ("domain", "space", "time")]
        if len(other) == 1:
            return other[0]
    return 0


def _geometry(fields, sizes, filename: str):
    """(range axis, spatial axes, spacing, origin, direction) of a 4-D header."""
    ndim = len(sizes)
    dirs = _vectors(fields["spacedirections"], filename) if "spacedirections" in fields else None
    if dirs is not None and len(dirs) != ndim:
        raise corrupt(filename, WHAT, f"space directions has {len(dirs)} entries for dimension {ndim}")
    r = _range_axis(fields, dirs, ndim)
    spatial = [a for a in range(ndim) if a != r]
    if dirs is not None:
        space = _SPACES.get(norm_key(fields.get("space", "lps")))
        if space is None:
            raise IngestError("bad_geometry", f"{filename}: NRRD space {fields['space'][:40]!r} is not supported",
                              "write the field in LPS or RAS space (as SimpleITK and Slicer do)")
        axes = np.array([dirs[a] for a in spatial if dirs[a] is not None], dtype=float)
        if axes.shape != (3, 3):
            raise corrupt(filename, WHAT, "space directions: need a vector for each of the 3 spatial axes")
        origin = parse_floats(fields["spaceorigin"], 3, filename, WHAT, "space origin") \
            if "spaceorigin" in fields else [0.0, 0.0, 0.0]
        origin, axes = flip_geometry_to_lps(space, origin, axes)
        spacing = np.linalg.norm(axes, axis=1)
        if np.any(spacing <= 0):
            raise IngestError("bad_geometry", f"{filename}: a space direction of zero length",
                              "write the field with the case image's geometry")
        return r, spatial, spacing, origin, (axes / spacing[:, None]).T
    sp = [v for v in re.split(r"\s+", fields.get("spacings", "").strip()) if v]
    spacing = [float(sp[a]) for a in spatial] if len(sp) == ndim else [1.0] * 3
    mins = [v for v in re.split(r"\s+", fields.get("axismins", "").strip()) if v]
    origin = [float(mins[a]) for a in spatial] if len(mins) == ndim else [0.0] * 3
    return r, spatial, spacing, origin, np.eye(3)


def _stream(f, encoding: str):
    if encoding == "gzip":
        return gzip.GzipFile(fileobj=f, mode="rb")
    if encoding == "bzip2":
        return bz2.BZ2File(f, mode="rb")
    return f


def _dtype(fields, filename: str) -> tuple[np.dtype | None, int]:
    """(float dtype with byte order, or None for any other type; item size for the size check)."""
    t = norm_key(fields.get("type", ""))
    if t in _TYPES:
        endian = fields.get("endian", "").strip().lower()
        if endian not in ("little", "big"):
            raise corrupt(filename, WHAT, f"endian = {endian[:20]!r}, expected little or big")
        return np.dtype(("<" if endian == "little" else ">") + _TYPES[t]), int(_TYPES[t][1])
    return None, _ITEMSIZE.get(t.replace("signed", "").replace("_t", ""), 8)


def read_nrrd(path: Path, filename: str, max_bytes: int, fmt: str = "nrrd") -> RawField:
    """An .nrrd/.nhdr upload with attached data: (Z, Y, X, 3) values and the grid in LPS."""
    with open_regular(path, filename) as f:
        fields, start = parse_header(read_head(f, filename, WHAT), filename)
        ndim = parse_ints(fields.get("dimension", ""), 1, filename, WHAT, "dimension")[0]
        sizes = parse_ints(fields.get("sizes", ""), ndim, filename, WHAT, "sizes")
        dtype, itemsize = _dtype(fields, filename)
        n = check_declared_size(filename, sizes, itemsize, max_bytes)
        if ndim != 4:
            raise bad_components(filename, f"a {ndim}-D NRRD of sizes {tuple(sizes)}")
        r, spatial, spacing, origin, direction = _geometry(fields, sizes, filename)
        if sizes[r] != 3:
            raise bad_components(filename, f"a NRRD with sizes {tuple(sizes)} whose component axis has "
                                 f"{sizes[r]} entries")
        if dtype is None:
            raise IngestError("bad_dtype", f"{filename} has type {fields.get('type')}; displacements must be "
                              "float32 or float64", "cast the field to float32 before saving")
        check_float(filename, dtype)
        if fields.get("lineskip", "0") != "0" or fields.get("byteskip", "0") != "0":
            raise IngestError("unsupported_encoding", f"{filename} sets line skip / byte skip; only data right "
                              "after the header is read", HINT)
        encoding = _ENCODINGS.get(norm_key(fields.get("encoding", "")))
        if encoding is None:
            raise IngestError("unsupported_encoding", f"{filename} has NRRD encoding "
                              f"{fields.get('encoding', '')[:20]!r}; raw, gzip and bzip2 are read", HINT)
        f.seek(start)
        flat = read_exact(_stream(f, encoding), n, dtype, filename, WHAT)
    arr = flat.reshape(sizes[::-1])  # C order: the last NRRD axis first
    values = np.moveaxis(arr, ndim - 1 - r, -1).astype(dtype.newbyteorder("="), copy=False)
    size = [sizes[a] for a in spatial]
    try:
        grid = grid_from_header(size, spacing, origin, np.asarray(direction).ravel())
    except ValueError as exc:
        raise IngestError("bad_geometry", f"{filename}: {exc}", "write the field with the case image's geometry") \
            from exc
    return RawField(values, grid, fmt)
