"""MetaImage uploads (.mha, and .mhd with its data attached): header parsed here, data decoded with numpy.

MetaIO ends the header at the first ``ElementDataFile`` line and accepts ``=`` or ``:`` as the
separator; so does this parser, and any spelling or case of that key ends the header too. Only
``ElementDataFile = LOCAL`` (data in the same file) is accepted: a path, ``LIST`` or a pattern
would make a reader open files on the server. Raw or zlib-compressed (``CompressedData``) data is
read with exactly the declared number of bytes. ITK is not involved.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from solver.conversions import grid_from_header

from .common import MAX_HEADER_BYTES, READ_CHUNK, bad_components, check_declared_size, check_float, open_regular, \
    read_exact
from .errors import IngestError, corrupt, external_data
from .raw import RawField
from .text_header import iter_lines, norm_key, parse_floats, parse_ints, read_head, split_line

WHAT = "MHA"
_ITEMSIZE = {"metchar": 1, "metuchar": 1, "metshort": 2, "metushort": 2, "metint": 4, "metuint": 4,
             "metlong": 4, "metulong": 4, "metlonglong": 8, "metulonglong": 8, "metfloat": 4, "metdouble": 8}
_FLOATS = {"metfloat": "f4", "metdouble": "f8"}
_ALIASES = {"origin": "offset", "position": "offset", "rotation": "transformmatrix",
            "orientation": "transformmatrix", "elementbyteordermsb": "binarydatabyteordermsb"}
HINT = "save a single .mha file (SimpleITK.WriteImage(img, 'field.mha'))"


def _bool(v: str) -> bool:
    return v.strip().lower() in ("true", "1", "yes")


def parse_header(head: bytes, filename: str) -> tuple[dict[str, str], int]:
    """(fields by normalized key, byte offset where the data starts). Refuses detached data."""
    fields: dict[str, str] = {}
    for text, end in iter_lines(head):
        if not text.strip():
            continue
        kv = split_line(text)
        if kv is None:
            raise corrupt(filename, WHAT, f"header line {text[:60]!r} has no '=' or ':'")
        key = _ALIASES.get(norm_key(kv[0]), norm_key(kv[0]))
        if "datafile" in key:
            if key != "elementdatafile" or kv[1].upper() != "LOCAL":
                raise external_data(filename, f"points at a separate data file ({kv[0]} = {kv[1][:200]!r}); "
                                    "only ElementDataFile = LOCAL is accepted", HINT)
            return fields, end
        if key in fields:
            raise corrupt(filename, WHAT, f"{kv[0]} appears twice in the header")
        fields[key] = kv[1]
    raise corrupt(filename, WHAT, "no ElementDataFile line in the header"
                  + (f" (first {MAX_HEADER_BYTES} bytes)" if len(head) >= MAX_HEADER_BYTES else ""))


def _geometry(fields: dict[str, str], ndims: int, filename: str):
    spacing = fields.get("elementspacing") or fields.get("elementsize")
    spacing = parse_floats(spacing, ndims, filename, WHAT, "ElementSpacing") if spacing else [1.0] * ndims
    origin = fields.get("offset")
    origin = parse_floats(origin, ndims, filename, WHAT, "Offset") if origin else [0.0] * ndims
    tm = fields.get("transformmatrix")
    # MetaIO stores one axis direction per row; ITK's direction matrix has them as columns.
    direction = (np.asarray(parse_floats(tm, ndims * ndims, filename, WHAT, "TransformMatrix")).reshape(ndims, ndims).T
                 if tm else np.eye(ndims))
    return spacing, origin, direction


def _check_supported(fields: dict[str, str], filename: str) -> None:
    if fields.get("objecttype", "Image").strip().lower() != "image":
        raise corrupt(filename, WHAT, f"ObjectType = {fields['objecttype'][:40]!r}, expected Image")
    if not _bool(fields.get("binarydata", "True")):
        raise IngestError("unsupported_encoding", f"{filename} stores its data as text (BinaryData = False)", HINT)
    if fields.get("headersize", "0").strip() not in ("0", ""):
        raise IngestError("unsupported_encoding", f"{filename} sets HeaderSize = {fields['headersize'][:20]!r}; "
                          "only data directly after the header is read", HINT)


class _Inflate:
    """A readinto() stream over zlib/gzip-compressed bytes of at most ``limit`` input bytes."""

    def __init__(self, f, limit: int | None):
        self.f, self.left = f, limit
        self.d = zlib.decompressobj(47)  # 32 + 15: zlib or gzip header, as MetaIO's inflateInit2
        self.pending = b""

    def readinto(self, view) -> int:
        """Fill ``view`` with inflated bytes; returns the count (0 at the end of the stream)."""
        want = len(view)
        while not self.pending and not self.d.eof:
            n = READ_CHUNK if self.left is None else min(READ_CHUNK, self.left)
            chunk = self.d.unconsumed_tail or (self.f.read(n) if n else b"")
            if not chunk:
                break
            if not self.d.unconsumed_tail and self.left is not None:
                self.left -= len(chunk)
            self.pending = self.d.decompress(chunk, want)
        out, self.pending = self.pending[:want], self.pending[want:]
        view[:len(out)] = out
        return len(out)


def read_metaimage(path: Path, filename: str, max_bytes: int, fmt: str = "mha") -> RawField:
    """An .mha/.mhd upload (data LOCAL): (Z, Y, X, 3) values and the header's grid."""
    with open_regular(path, filename) as f:
        fields, start = parse_header(read_head(f, filename, WHAT), filename)
        _check_supported(fields, filename)
        ndims = parse_ints(fields.get("ndims", ""), 1, filename, WHAT, "NDims")[0]
        if not 1 <= ndims <= 7:
            raise corrupt(filename, WHAT, f"NDims = {ndims}")
        size = parse_ints(fields.get("dimsize", ""), ndims, filename, WHAT, "DimSize")
        ncomp = parse_ints(fields.get("elementnumberofchannels", "1"), 1, filename, WHAT, "ElementNumberOfChannels")[0]
        etype = norm_key(fields.get("elementtype", "")).replace("_", "")
        if etype not in _ITEMSIZE:
            raise corrupt(filename, WHAT, f"ElementType = {fields.get('elementtype', '')[:40]!r}")
        n = check_declared_size(filename, tuple(size) + (ncomp,), _ITEMSIZE[etype], max_bytes)
        if ndims != 3 or ncomp != 3:
            raise bad_components(filename, f"a {ndims}-D image of size {tuple(size)} with {ncomp} component(s)")
        if etype not in _FLOATS:
            raise IngestError("bad_dtype", f"{filename} has pixel type {fields['elementtype']}; displacements "
                              "must be float32 or float64", "cast the field to float32 before saving")
        dtype = np.dtype((">" if _bool(fields.get("binarydatabyteordermsb", "False")) else "<") + _FLOATS[etype])
        check_float(filename, dtype)
        spacing, origin, direction = _geometry(fields, ndims, filename)
        f.seek(start)
        flat = _read_data(f, fields, n, dtype, start, filename)
    values = flat.reshape(size[2], size[1], size[0], 3).astype(dtype.newbyteorder("="), copy=False)
    try:
        grid = grid_from_header(size, spacing, origin, direction.ravel())
    except ValueError as exc:
        raise IngestError("bad_geometry", f"{filename}: {exc}", "write the field with the case image's geometry") \
            from exc
    return RawField(values, grid, fmt)


def _read_data(f, fields, n: int, dtype, start: int, filename: str) -> np.ndarray:
    if not _bool(fields.get("compresseddata", "False")):
        return read_exact(f, n, dtype, filename, WHAT)
    left = f.seek(0, 2) - start
    f.seek(start)
    declared = fields.get("compresseddatasize")
    if declared is not None:
        # MetaIO allocates this many bytes for the compressed stream before reading it.
        csize = parse_ints(declared, 1, filename, WHAT, "CompressedDataSize")[0]
        if csize > left:
            raise corrupt(filename, WHAT, f"CompressedDataSize {csize} exceeds the file size")
        left = csize
    return read_exact(_Inflate(f, left), n, dtype, filename, WHAT)
