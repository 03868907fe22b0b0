"""ITK reads of uploaded bytes, in a child process with a time and an address-space limit.

Only a header ever goes to ITK (the readers decode the data themselves), and it goes as bytes
on a pipe into a file the child writes itself: ITK never opens the uploaded file, so it cannot
follow a path the upload names, block on a FIFO or device, or hold an API thread. A child
that hangs is killed after ``timeout_s``; one that allocates past ``mem_bytes`` fails.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from .errors import IngestError, corrupt

CHILD = Path(__file__).with_name("_itk_child.py")
TIMEOUT_S = 30.0
MEM_BYTES = 2 << 30  # address space: SimpleITK's import maps about 0.5 GiB; a header needs little more
CPU_S = 20


def itk_header_info(header: bytes, suffix: str, filename: str, what: str, *, timeout_s: float = TIMEOUT_S,
                    mem_bytes: int = MEM_BYTES) -> dict:
    """Size, spacing, origin and direction as ITK reads ``header`` (bytes of a file named ``*suffix``).

    Raises IngestError ``corrupt_file`` when ITK refuses the header or the child dies, and
    ``read_timeout`` when it runs past ``timeout_s``."""
    env = {"PATH": os.environ.get("PATH", ""), "ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS": "1",
           "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-I", str(CHILD), str(int(mem_bytes)), str(CPU_S), suffix]
    try:
        done = subprocess.run(cmd, input=header, capture_output=True, timeout=timeout_s, env=env, check=False)
    except subprocess.TimeoutExpired:
        raise IngestError("read_timeout", f"reading the {what} header of {filename} took over {timeout_s:.0f} s "
                          "and was stopped", f"re-save the field as a standard {what} file") from None
    if done.returncode != 0:
        raise corrupt(filename, what, f"the header reader stopped (exit {done.returncode})")
    try:
        info = json.loads(done.stdout.decode("utf-8", "replace").strip().splitlines()[-1])
    except (ValueError, IndexError):
        raise corrupt(filename, what, "the header reader gave no answer") from None
    if "error" in info:
        raise corrupt(filename, what, info["error"])
    return info
