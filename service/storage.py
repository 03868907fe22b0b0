"""Uploads: the multipart body is parsed as it streams in, the file part goes straight to disk.

Memory stays bounded by one network chunk: nothing holds the request whole. The file is written to
a temp path under a server-generated name while its sha256 and size are computed; a running byte
limit aborts with 413. :func:`commit_upload` renames it atomically into place once it is accepted.

Limits on the form itself: at most :data:`MAX_PARTS` parts (repeated names count), each name once,
part headers of at most :data:`MAX_PART_HEADER_BYTES`, a boundary of at most 70 characters
(RFC 2046), and a file name of at most 255 characters without control or bidi characters.
A disk that is full or cannot be written answers 507 / 503 without naming any server path.

A temp file carries an flock from creation until it is committed or discarded, so temp files of
uploads that were killed mid-way (no lock: it died with the process) are removed at service start
(:func:`clean_tmp`) while those of other live API processes are left alone; :func:`find_orphans` / :func:`remove_orphans` deal with stored files that
no submission row points at.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import os
import unicodedata
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import AsyncIterator

from python_multipart.multipart import MultipartParser, parse_options_header

from .ingest import IngestError, detect_format, suffix_of
from .orphans import TMP_DIR, Orphans, clean_tmp, find_orphans, lock_in_use, remove_orphans

log = logging.getLogger(__name__)
__all__ = ["FILE_FIELD", "TMP_DIR", "Orphans", "ReceivedUpload", "UploadTooLarge", "check_filename", "clean_tmp",
           "commit_upload", "find_orphans", "lock_in_use", "receive_upload", "remove_orphans", "storage_error"]

FILE_FIELD = "field"
MAX_FORM_FIELD_BYTES = 64 * 1024
MAX_FORM_FIELDS = 32
MAX_PARTS = 16                 # the form has six fields; every part counts, repeated names too
MAX_PART_HEADERS = 16
MAX_PART_HEADER_BYTES = 8 * 1024
MAX_BOUNDARY = 70              # RFC 2046
MAX_CONTENT_TYPE = 1024
MAX_FILENAME = 255
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


class UploadTooLarge(IngestError):
    def __init__(self, limit: int):
        super().__init__("too_large", f"upload exceeds the limit of {limit / 2**20:.1f} MiB",
                         "send a float32 field on the case grid; gzip-compressed NIfTI is smaller")


def storage_error(exc: OSError) -> IngestError:
    """``storage_full`` (507) or ``storage_unavailable`` (503) for an OS error while storing; no path."""
    if exc.errno in _FULL:
        log.error("upload storage is full: %s", exc)
        return IngestError("storage_full", "the server has no space left to store uploads",
                           "try again later; the organisers have been told (it is in the service log)")
    log.error("upload storage cannot be written: %s", exc)
    return IngestError("storage_unavailable", "the server cannot store uploads right now",
                       "try again later; the organisers have been told (it is in the service log)")


@dataclass
class ReceivedUpload:
    path: Path          # temp file, server-generated name, deleted unless committed
    filename: str       # as the client named it; only its suffix is used
    format: str
    size: int
    sha256: str
    fields: dict[str, str] = field(default_factory=dict)
    lock_fd: int | None = field(default=None, repr=False)  # flock held while the temp file is in use

    def release(self) -> None:
        """Drop the in-use lock (after commit or discard); :func:`clean_tmp` may then remove a temp file."""
        if self.lock_fd is not None:
            os.close(self.lock_fd)
            self.lock_fd = None

    def discard(self) -> None:
        """Delete the received file (no error if already gone)."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        self.release()


def check_filename(raw: bytes) -> str:
    """The client's file name (base name only), refused when not UTF-8, too long or with control/bidi characters."""
    try:
        name = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise IngestError("bad_filename", "the file name is not UTF-8", "name the file e.g. field.nii.gz") from None
    if len(name) > MAX_FILENAME:
        raise IngestError("bad_filename", f"the file name has {len(name)} characters, at most {MAX_FILENAME}",
                          "name the file e.g. field.nii.gz")
    if any(unicodedata.category(c) in ("Cc", "Cf") for c in name):
        raise IngestError("bad_filename", "the file name contains control or formatting characters",
                          "name the file e.g. field.nii.gz")
    return Path(name.replace("\\", "/")).name or "upload"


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
        self._parts = 0
        self._head_bytes = 0

    def callbacks(self) -> dict:
        """The multipart parser callbacks bound to this receiver."""
        return {"on_part_begin": self.on_part_begin, "on_part_data": self.on_part_data,
                "on_part_end": self.on_part_end, "on_header_field": self.on_header_field,
                "on_header_value": self.on_header_value, "on_header_end": self.on_header_end,
                "on_headers_finished": self.on_headers_finished}

    def on_part_begin(self) -> None:
        """Count a form part; IngestError beyond the part limit."""
        self._parts += 1
        if self._parts > MAX_PARTS:
            raise IngestError("too_many_parts", f"the form has more than {MAX_PARTS} parts",
                              "send one file (field) and the fields method, convention, frame, units, runtime_s")
        self._headers, self._head_bytes = {}, 0

    def _grow_head(self, n: int) -> None:
        self._head_bytes += n
        if self._head_bytes > MAX_PART_HEADER_BYTES:
            raise IngestError("bad_multipart", f"the headers of a form part exceed {MAX_PART_HEADER_BYTES} bytes",
                              "let curl or httpx build the form")

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        """Accumulate a part header's name (bounded)."""
        self._grow_head(end - start)
        self._hdr_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        """Accumulate a part header's value (bounded)."""
        self._grow_head(end - start)
        self._hdr_value += data[start:end]

    def on_header_end(self) -> None:
        """Store one part header; reject a part with too many headers."""
        if len(self._headers) >= MAX_PART_HEADERS:
            raise IngestError("bad_multipart", "a form part has too many headers", "let curl or httpx build the form")
        self._headers[bytes(self._hdr_field).lower()] = bytes(self._hdr_value)
        self._hdr_field.clear()
        self._hdr_value.clear()

    def on_headers_finished(self) -> None:
        """Start a part: open the upload file for the ``field`` part, else start a form field."""
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        self._name = name
        if b"filename" in opts and name == FILE_FIELD:
            self._open_file(check_filename(opts[b"filename"]))
        elif b"filename" in opts:
            raise IngestError("unexpected_file", f"file in form field {name[:100]!r}; the field file goes in 'field'",
                              "send the displacement field as -F field=@FILE")
        else:
            if name in self.fields or name == FILE_FIELD:
                raise IngestError("duplicate_field", f"form field {name[:100]!r} appears more than once",
                                  "send each form field once")
            if len(self.fields) >= MAX_FORM_FIELDS:
                raise IngestError("too_many_fields", "too many form fields", "")
            self._buf = bytearray()

    def _open_file(self, filename: str) -> None:
        if self.upload is not None:
            raise IngestError("duplicate_field", "more than one file in the form", "send exactly one field=@FILE")
        fmt = detect_format(filename)  # 415 before a byte is stored
        path = self.tmp_dir / f"tmp-{uuid.uuid4().hex}{suffix_of(filename)}"
        try:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            self._fh = open(path, "xb")
            lock_fd = lock_in_use(path)
        except OSError as exc:
            raise storage_error(exc) from None
        self.upload = ReceivedUpload(path=path, filename=filename, format=fmt, size=0, sha256="", lock_fd=lock_fd)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        """Append part bytes to the upload file (hashed) or the form field, enforcing the size limits."""
        if self._fh is not None:
            chunk = data[start:end]
            self.upload.size += len(chunk)
            if self.upload.size > self.limit:
                raise UploadTooLarge(self.limit)
            self._hash.update(chunk)
            try:
                self._fh.write(chunk)
            except OSError as exc:
                raise storage_error(exc) from None
        elif self._buf is not None:
            self._buf += data[start:end]
            if len(self._buf) > MAX_FORM_FIELD_BYTES:
                raise IngestError("field_too_large", f"form field {self._name[:100]!r} is too large", "")

    def on_part_end(self) -> None:
        """Finish a part: close the upload file and record its SHA-256, or store the form field's value."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            try:
                fh.close()
            except OSError as exc:
                raise storage_error(exc) from None
            self.upload.sha256 = self._hash.hexdigest()
        elif self._buf is not None:
            self.fields[self._name] = self._buf.decode("utf-8", "replace")
            self._buf = None

    def abort(self) -> None:
        """Close and delete a partly written upload."""
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError:
                pass
            self._fh = None
        if self.upload is not None:
            self.upload.discard()


def _boundary(content_type: str) -> bytes:
    if len(content_type) > MAX_CONTENT_TYPE:
        raise IngestError("bad_content_type", f"the Content-Type header has {len(content_type)} characters, "
                          f"at most {MAX_CONTENT_TYPE}", "let curl or httpx build the form")
    ctype, opts = parse_options_header(content_type or "")
    boundary = opts.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise IngestError("not_multipart", "the request body must be multipart/form-data",
                          "curl -F field=@FILE -F method=NAME ...")
    if len(boundary) > MAX_BOUNDARY:
        raise IngestError("bad_content_type", f"the multipart boundary has {len(boundary)} characters, at most "
                          f"{MAX_BOUNDARY} (RFC 2046)", "let curl or httpx build the form")
    return boundary


async def receive_upload(content_type: str, body: AsyncIterator[bytes], tmp_dir: Path, limit: int) -> ReceivedUpload:
    """Stream a multipart/form-data body into a temp file. Raises IngestError (4xx/5xx storage) on bad input."""
    boundary = _boundary(content_type)
    rx = _Receiver(tmp_dir, limit)
    try:
        parser = MultipartParser(boundary, rx.callbacks(), max_size=limit + MAX_FORM_FIELDS * MAX_FORM_FIELD_BYTES,
                                 max_header_count=MAX_PART_HEADERS, max_header_size=MAX_PART_HEADER_BYTES)
        async for chunk in body:
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except IngestError:
        rx.abort()
        raise
    except Exception as exc:  # noqa: BLE001 - python-multipart raises several kinds on malformed bodies
        rx.abort()
        raise IngestError("bad_multipart", f"malformed multipart body: {str(exc)[:200]}",
                          "let curl or httpx build the form") from exc
    if rx._fh is not None:  # body ended inside the file part
        rx.abort()
        raise IngestError("bad_multipart", "the multipart body ended before the file part did",
                          "the upload was interrupted; send it again")
    if rx.upload is None:
        raise IngestError("missing_file", "no file in form field 'field'", "send -F field=@FILE")
    rx.upload.fields = rx.fields
    return rx.upload


def commit_upload(upload: ReceivedUpload, data_dir: Path, case_pk: int) -> Path:
    """Atomic move into the data store at ``uploads/<case pk>/<uuid><suffix>`` (service.blobs);
    returns that key as a path relative to data_dir."""
    from .blobs import LocalStore

    store = LocalStore(data_dir)
    key = f"uploads/{case_pk}/{uuid.uuid4().hex}{suffix_of(upload.filename)}"
    try:
        store.write_atomic(key, upload.path)
    except OSError as exc:
        raise storage_error(exc) from None
    upload.path = store.local_path(key)
    upload.release()
    return Path(key)
