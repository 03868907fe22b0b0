"""ITK reads of uploaded bytes, in a child process with a time and an address-space limit.

Only a header ever goes to ITK (the readers decode the data themselves), and it goes as bytes
on a pipe into a file the child writes itself: ITK never opens the uploaded file, so it cannot
follow a path the upload names, block on a FIFO or device, or hold an API thread. The child is
long-lived (one per process, started on first use; importing SimpleITK costs a fraction of a
second), answers one request at a time, runs with RLIMIT_AS, and is killed and replaced when an
answer takes longer than ``timeout_s`` or when it dies.
"""
from __future__ import annotations

import atexit
import json
import os
import select
import struct
import subprocess
import sys
import threading
from pathlib import Path

from .errors import IngestError, corrupt

CHILD = Path(__file__).with_name("_itk_child.py")
TIMEOUT_S = 30.0
MEM_BYTES = 2 << 30  # address space: SimpleITK's import maps about 0.4 GiB; a header needs little more

_lock = threading.Lock()
_children: dict[int, tuple[int, subprocess.Popen]] = {}  # mem_bytes -> (owner pid, child)


def _start(mem_bytes: int) -> subprocess.Popen:
    env = {"PATH": os.environ.get("PATH", ""), "ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-I", str(CHILD), str(int(mem_bytes))], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, close_fds=True)


def _child(mem_bytes: int) -> subprocess.Popen:
    owner, proc = _children.get(mem_bytes, (None, None))
    if owner != os.getpid() or proc.poll() is not None:  # none yet, inherited through fork, or dead
        proc = _start(mem_bytes)
        _children[mem_bytes] = (os.getpid(), proc)
    return proc


def _drop(mem_bytes: int) -> None:
    owner, proc = _children.pop(mem_bytes, (None, None))
    if proc is not None and owner == os.getpid():
        proc.kill()
        proc.wait()


def child_pid(mem_bytes: int = MEM_BYTES) -> int | None:
    """Pid of this process's ITK child for ``mem_bytes`` (bytes of address space), None if there is none."""
    with _lock:
        owner, proc = _children.get(mem_bytes, (None, None))
        return proc.pid if proc is not None and owner == os.getpid() else None


def stop() -> None:
    """Stop this process's ITK children (they are started again when needed)."""
    with _lock:
        for mem in list(_children):
            _drop(mem)


atexit.register(stop)


def _ask(header: bytes, suffix: str, timeout_s: float, mem_bytes: int) -> bytes | None:
    """One JSON line from the child, b'' if it died, None on timeout (then it is killed)."""
    proc = _child(mem_bytes)
    try:
        proc.stdin.write(struct.pack("<II", len(suffix), len(header)) + suffix.encode("ascii") + header)
        proc.stdin.flush()
    except (BrokenPipeError, OSError):
        _drop(mem_bytes)
        return b""
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    if not ready:
        _drop(mem_bytes)
        return None
    line = proc.stdout.readline()
    if not line:
        _drop(mem_bytes)
    return line


def itk_header_info(header: bytes, suffix: str, filename: str, what: str, *, timeout_s: float = TIMEOUT_S,
                    mem_bytes: int = MEM_BYTES) -> dict:
    """Size, spacing, origin and direction as ITK reads ``header`` (bytes of a file named ``*suffix``).

    Raises IngestError ``corrupt_file`` when ITK refuses the header or the child dies, and
    ``read_timeout`` when it runs past ``timeout_s``."""
    with _lock:
        line = _ask(header, suffix, timeout_s, mem_bytes)
    if line is None:
        raise IngestError("read_timeout", f"reading the {what} header of {filename} took over {timeout_s:g} s "
                          "and was stopped", f"re-save the field as a standard {what} file")
    try:
        info = json.loads(line.decode("utf-8", "replace"))
    except ValueError:
        raise corrupt(filename, what, "the header reader stopped without an answer") from None
    if "error" in info:
        raise corrupt(filename, what, info["error"])
    return info
