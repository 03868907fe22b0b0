"""Line-by-line parsing of the text headers of MetaImage and NRRD, strict about what it accepts.

Both formats put ``key = value`` / ``key: value`` lines before the data in the same file. Keys
are compared after :func:`norm_key` (any case, spaces, dashes and underscores ignored), so no
spelling of a key slips past a check that another reader would honour.
"""
from __future__ import annotations

import math
import re

from .common import MAX_HEADER_BYTES
from .errors import corrupt

_SEPARATOR = re.compile(r"[=:]")


def norm_key(key: str) -> str:
    """'Element Data_File' -> 'elementdatafile'."""
    return re.sub(r"[\s_\-]", "", key).lower()


def split_line(text: str) -> tuple[str, str] | None:
    """(key, value) at the first '=' or ':' (both separate a key in MetaIO), None without a separator."""
    m = _SEPARATOR.search(text)
    if m is None:
        return None
    return text[:m.start()].strip(), text[m.end():].strip()


def iter_lines(head: bytes):
    """(text, end offset) of each newline-terminated line of ``head``; a last unterminated line is left out."""
    pos = 0
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            return
        yield head[pos:nl].decode("latin-1").rstrip("\r"), nl + 1
        pos = nl + 1


def read_head(f, filename: str, what: str) -> bytes:
    """The first MAX_HEADER_BYTES of an open file (the header must end within them)."""
    head = f.read(MAX_HEADER_BYTES)
    if not head:
        raise corrupt(filename, what, "empty file")
    return head


def parse_floats(value: str, n: int, filename: str, what: str, key: str) -> list[float]:
    """Exactly ``n`` finite floats separated by spaces, commas or parentheses."""
    parts = [p for p in re.split(r"[\s,()]+", value) if p]
    try:
        out = [float(p) for p in parts]
    except ValueError:
        raise corrupt(filename, what, f"{key} = {value[:80]!r} is not a list of numbers") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise corrupt(filename, what, f"{key} needs {n} finite numbers, got {value[:80]!r}")
    return out


def parse_ints(value: str, n: int | None, filename: str, what: str, key: str) -> list[int]:
    """Non-negative integers; exactly ``n`` of them unless ``n`` is None."""
    parts = value.split()
    if not parts or not all(p.isdigit() for p in parts) or (n is not None and len(parts) != n):
        raise corrupt(filename, what, f"{key} = {value[:80]!r}")
    return [int(p) for p in parts]
