"""Uploads: the multipart body is parsed as it streams in, the file part goes straight to disk.

Memory stays bounded by one network chunk: nothing holds the request whole. The file is written to
a temp path under a server-generated name while its sha256 and size are computed; a running byte
limit aborts with 413. :func:`commit_upload` renames it atomically into place once it is accepted.
"""
from __future__ import annotations

import hashlib
import logging
import os
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import AsyncIterator

from python_multipart.multipart import MultipartParser, parse_options_header

from .ingest import IngestError, detect_format, suffix_of

log = logging.getLogger(__name__)

FILE_FIELD = "field"
MAX_FORM_FIELD_BYTES = 64 * 1024
MAX_FORM_FIELDS = 32


class UploadTooLarge(IngestError):
    def __init__(self, limit: int):
        super().__init__("too_large", f"upload exceeds the limit of {limit / 2**20:.1f} MiB",
                         "send a float32 field on the case grid; gzip-compressed NIfTI is smaller")


@dataclass
class ReceivedUpload:
    path: Path          # temp file, server-generated name, deleted unless committed
    filename: str       # as the client named it; only its suffix is used
    format: str
    size: int
    sha256: str
    fields: dict[str, str] = field(default_factory=dict)

    def discard(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


class _Receiver:
    """python-multipart callbacks: small form fields into a dict, the file part into a temp file."""

    def __init__(self, tmp_dir: Path, limit: int):
        self.tmp_dir, self.limit = tmp_dir, limit
        self.fields: dict[str, str] = {}
        self.upload: ReceivedUpload | None = None
        self._hash = hashlib.sha256()
        self._fh = None
        self._name: str | None = None
        self._buf: bytearray | None = None
        self._hdr_field = bytearray()
        self._hdr_value = bytearray()
        self._headers: dict[bytes, bytes] = {}
        self.error: IngestError | None = None

    def callbacks(self) -> dict:
        return {"on_part_begin": self.on_part_begin, "on_part_data": self.on_part_data,
                "on_part_end": self.on_part_end, "on_header_field": self.on_header_field,
                "on_header_value": self.on_header_value, "on_header_end": self.on_header_end,
                "on_headers_finished": self.on_headers_finished}

    def on_part_begin(self) -> None:
        self._headers = {}

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hdr_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hdr_value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[bytes(self._hdr_field).lower()] = bytes(self._hdr_value)
        self._hdr_field.clear()
        self._hdr_value.clear()

    def on_headers_finished(self) -> None:
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        self._name = name
        if b"filename" in opts and name == FILE_FIELD:
            if self.upload is not None:
                raise IngestError("duplicate_field", "more than one file in the form", "send exactly one field=@FILE")
            filename = Path(opts[b"filename"].decode("utf-8", "replace")).name or "upload"
            fmt = detect_format(filename)  # 415 before a byte is stored
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            path = self.tmp_dir / f"tmp-{uuid.uuid4().hex}{suffix_of(filename)}"
            self._fh = open(path, "wb")
            self.upload = ReceivedUpload(path=path, filename=filename, format=fmt, size=0, sha256="")
        elif b"filename" in opts:
            raise IngestError("unexpected_file", f"file in form field {name!r}; the field file goes in 'field'",
                              "send the displacement field as -F field=@FILE")
        else:
            if len(self.fields) >= MAX_FORM_FIELDS:
                raise IngestError("too_many_fields", "too many form fields", "")
            self._buf = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self._fh is not None:
            chunk = data[start:end]
            self.upload.size += len(chunk)
            if self.upload.size > self.limit:
                raise UploadTooLarge(self.limit)
            self._hash.update(chunk)
            self._fh.write(chunk)
        elif self._buf is not None:
            self._buf += data[start:end]
            if len(self._buf) > MAX_FORM_FIELD_BYTES:
                raise IngestError("field_too_large", f"form field {self._name!r} is too large", "")

    def on_part_end(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
            self.upload.sha256 = self._hash.hexdigest()
        elif self._buf is not None:
            self.fields[self._name] = self._buf.decode("utf-8", "replace")
            self._buf = None

    def abort(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self.upload is not None:
            self.upload.discard()


async def receive_upload(content_type: str, body: AsyncIterator[bytes], tmp_dir: Path, limit: int) -> ReceivedUpload:
    """Stream a multipart/form-data body into a temp file. Raises IngestError (4xx) on bad input."""
    ctype, opts = parse_options_header(content_type or "")
    boundary = opts.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise IngestError("not_multipart", "the request body must be multipart/form-data",
                          "curl -F field=@FILE -F method=NAME ...")
    rx = _Receiver(tmp_dir, limit)
    parser = MultipartParser(boundary, rx.callbacks(), max_size=limit + MAX_FORM_FIELDS * MAX_FORM_FIELD_BYTES)
    try:
        async for chunk in body:
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except IngestError:
        rx.abort()
        raise
    except Exception as exc:  # noqa: BLE001 - python-multipart raises several kinds on malformed bodies
        rx.abort()
        if "max_size" in str(exc) or "exceed" in str(exc).lower():
            raise UploadTooLarge(limit) from exc
        raise IngestError("bad_multipart", f"malformed multipart body: {exc}", "let curl or httpx build the form") from exc
    if rx._fh is not None:  # body ended inside the file part
        rx.abort()
        raise IngestError("bad_multipart", "the multipart body ended before the file part did",
                          "the upload was interrupted; send it again")
    if rx.upload is None:
        raise IngestError("missing_file", "no file in form field 'field'", "send -F field=@FILE")
    rx.upload.fields = rx.fields
    return rx.upload


def commit_upload(upload: ReceivedUpload, data_dir: Path, case_pk: int) -> Path:
    """Atomic rename into ``uploads/<case pk>/<uuid><suffix>``; returns the path relative to data_dir."""
    rel = Path("uploads") / str(case_pk) / f"{uuid.uuid4().hex}{suffix_of(upload.filename)}"
    dst = data_dir / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(upload.path, dst)
    upload.path = dst
    return rel
