"""Where the service keeps its files: one small interface over bundles, uploads and exports.

Every caller (case registration, the scorer's bundle and upload reads, the NIfTI exports, the
upload commit, the orphan scan) goes through a :class:`BlobStore`, keyed by POSIX-style relative
keys under the data dir:

- ``cases/<suite>/<case_id>.h5``: bundles (:data:`CASES`)
- ``uploads/<case pk>/<uuid><suffix>``: stored uploads; ``Submission.file_path`` is this key
- ``exports/<case pk>/<name>``: NIfTI files exported from a bundle

:class:`LocalStore` keeps them as files under a root folder (the data dir) and names them with
``file://`` URIs. A multi-machine deployment needs every API and worker process to see the same
blobs: the same data dir on a shared filesystem (NFS, CephFS, EFS; with atomic rename within a
folder), or another implementation of this interface (an object store), added in :func:`data_store`
without touching the callers. Libraries that open files by name (h5py, SimpleITK, nibabel) get one
through :meth:`BlobStore.local_path`: the file itself here; a remote store would fetch a copy.
"""
from __future__ import annotations

import os
import shutil
import uuid
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO
from urllib.parse import quote, unquote, urlsplit

CASES, UPLOADS, EXPORTS = "cases", "uploads", "exports"
MAX_KEY = 1024
PART_MARK = ".part-"  # write_atomic's temporary names: ".<name>.part-<hex>", never listed


class BadKey(ValueError):
    """A key that is not a clean relative POSIX path (empty, absolute, '..', control characters)."""


def check_key(key: str) -> str:
    """``key`` if it is a clean relative POSIX path of at most 1024 characters; BadKey otherwise."""
    if not isinstance(key, str) or not key or len(key) > MAX_KEY:
        raise BadKey(f"bad key {key!r}: a non-empty relative path of at most {MAX_KEY} characters")
    if key.startswith("/") or "\\" in key or any(ord(c) < 32 or ord(c) == 127 for c in key):
        raise BadKey(f"bad key {key!r}: relative, '/'-separated, no control characters")
    if any(part in ("", ".", "..") for part in key.split("/")):
        raise BadKey(f"bad key {key!r}: no empty, '.' or '..' segments")
    return key


@dataclass(frozen=True)
class BlobInfo:
    key: str
    size: int      # bytes
    mtime_ns: int  # last write, ns since the epoch


class BlobStore(ABC):
    """The operations the service needs on its files; keys are checked by :func:`check_key`."""

    @abstractmethod
    def uri(self, key: str) -> str:
        """A URI naming the blob (``file:///...`` for :class:`LocalStore`)."""

    @abstractmethod
    def key_of(self, ref: str | os.PathLike) -> str:
        """The key of a key, a URI of this store or a local path inside it; BadKey otherwise."""

    @abstractmethod
    def open_read(self, key: str) -> BinaryIO:
        """A binary file object positioned at the start (FileNotFoundError if absent)."""

    @abstractmethod
    def write_atomic(self, key: str, data: bytes | BinaryIO | os.PathLike) -> BlobInfo:
        """Store ``data`` under ``key``: readers see the old blob or the whole new one, never a part.
        A local path given as ``data`` is consumed (moved in)."""

    @abstractmethod
    def exists(self, key: str) -> bool:
        """True if the blob exists."""

    @abstractmethod
    def stat(self, key: str) -> BlobInfo:
        """Size and modification time (FileNotFoundError if absent)."""

    @abstractmethod
    def delete(self, key: str) -> bool:
        """Remove the blob; False if it was not there."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[BlobInfo]:
        """Every blob whose key starts with ``prefix`` (a folder when it ends with '/'), sorted by key."""

    @abstractmethod
    def local_path(self, ref: str | os.PathLike) -> Path:
        """A local file holding the blob's bytes, for libraries that open files by name (not checked to exist)."""


class LocalStore(BlobStore):
    """Blobs as files under ``root``. Writes go to a hidden temp file in the target folder, then
    ``os.replace``: atomic on one filesystem, so a crash leaves the old file or the new one."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()

    def __repr__(self) -> str:
        return f"LocalStore({str(self.root)!r})"

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def uri(self, key: str) -> str:
        """The ``file://`` URI of a key."""
        return "file://" + quote(self._path(key).as_posix())

    def key_of(self, ref: str | os.PathLike) -> str:
        """The key of a ``file://`` URI or a path under the store's root."""
        s = os.fspath(ref)
        if s.startswith("file://"):
            s = unquote(urlsplit(s).path)
        p = Path(s)
        if not p.is_absolute():
            return check_key(Path(s).as_posix() if os.sep != "/" else s)
        try:
            rel = Path(os.path.normpath(p)).relative_to(self.root)
        except ValueError:
            raise BadKey(f"{s!r} is not inside {self.root}") from None
        return check_key(rel.as_posix())

    def local_path(self, ref: str | os.PathLike) -> Path:
        # An absolute path outside the root is a bundle imported in place (`physreg admin import PATH`):
        # it stays where it is, which only a local store can serve.
        """A local filesystem path for a key, URI or path."""
        s = os.fspath(ref)
        if s.startswith("file://") or Path(s).is_absolute():
            try:
                return self._path(self.key_of(s))
            except BadKey:
                return Path(unquote(urlsplit(s).path) if s.startswith("file://") else s)
        return self._path(s)

    def open_read(self, key: str) -> BinaryIO:
        """Open a blob for binary reading."""
        return open(self._path(key), "rb")

    def write_atomic(self, key: str, data: bytes | BinaryIO | os.PathLike) -> BlobInfo:
        """Write bytes, a stream or a file to a key atomically (temporary file, then rename)."""
        dst = self._path(key)
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(f".{dst.name}{PART_MARK}{uuid.uuid4().hex[:12]}")
        try:
            if isinstance(data, (str, os.PathLike)):
                try:
                    os.replace(data, dst)  # same filesystem: a rename, atomic; the source is consumed
                    return self.stat(key)
                except OSError:
                    shutil.copyfile(data, tmp)
                    os.unlink(data)
            else:
                with open(tmp, "xb") as fh:
                    if isinstance(data, (bytes, bytearray, memoryview)):
                        fh.write(data)
                    else:
                        shutil.copyfileobj(data, fh, 1 << 20)
            os.replace(tmp, dst)
        finally:
            if tmp.exists():
                tmp.unlink()
        return self.stat(key)

    def exists(self, key: str) -> bool:
        """Whether a blob exists under this key."""
        return self._path(key).is_file()

    def stat(self, key: str) -> BlobInfo:
        """Size (bytes) and modification time (ns) of a blob."""
        st = self._path(key).stat()
        return BlobInfo(key, st.st_size, st.st_mtime_ns)

    def delete(self, key: str) -> bool:
        """Delete a blob; False if it did not exist."""
        try:
            self._path(key).unlink()
            return True
        except FileNotFoundError:
            return False

    def list(self, prefix: str = "") -> list[BlobInfo]:
        """Blobs whose key starts with ``prefix``, without following symlinked folders."""
        folder = prefix.rsplit("/", 1)[0] if "/" in prefix else ""
        top = self._path(folder) if folder else self.root
        out = []
        for dirpath, _dirs, files in os.walk(top):  # does not follow symlinked folders
            for name in files:
                if PART_MARK in name and name.startswith("."):
                    continue
                p = Path(dirpath) / name
                key = p.relative_to(self.root).as_posix()
                if not key.startswith(prefix):
                    continue
                try:
                    st = p.stat()
                except FileNotFoundError:  # removed meanwhile
                    continue
                if p.is_file():
                    out.append(BlobInfo(key, st.st_size, st.st_mtime_ns))
        return sorted(out, key=lambda b: b.key)


def data_store(settings) -> BlobStore:
    """The store behind ``settings.data_dir`` (the one place a deployment would choose another kind)."""
    return LocalStore(settings.data_dir)
