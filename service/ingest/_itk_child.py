"""Child process of :mod:`service.ingest.itk_sandbox`: ITK reads image headers, nothing else.

Runs as a script (``python -I _itk_child.py MEM_BYTES``); the address-space limit is set before
SimpleITK is imported. Requests arrive on stdin as ``<u32 suffix length><u32 data length>``
followed by the suffix and the header bytes; each gets one JSON line on stdout. The child
exits when stdin closes (its parent went away).
"""
import json
import os
import resource
import struct
import sys
import tempfile

MAX_REQUEST = 1 << 20


def _read(n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sys.stdin.buffer.read(n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return buf


def _info(sitk, path: str) -> dict:
    reader = sitk.ImageFileReader()
    reader.SetFileName(path)
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        return {"error": str(exc).strip().splitlines()[-1][:200]}
    return {"size": list(reader.GetSize()), "spacing": list(reader.GetSpacing()),
            "origin": list(reader.GetOrigin()), "direction": list(reader.GetDirection())}


def main() -> int:
    """Answer header-info requests from stdin with SimpleITK under an address-space limit (argv[1], bytes); returns the
    exit code."""
    mem = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    with tempfile.TemporaryDirectory(prefix="physreg-itk-") as d:
        while True:
            try:
                ns, nd = struct.unpack("<II", _read(8))
                if ns > 16 or nd > MAX_REQUEST:
                    return 2
                suffix = _read(ns).decode("ascii")
                data = _read(nd)
            except EOFError:
                return 0
            path = os.path.join(d, "header" + suffix)
            with open(path, "wb") as f:
                f.write(data)
            sys.stdout.write(json.dumps(_info(sitk, path)) + "\n")
            sys.stdout.flush()
            os.unlink(path)


if __name__ == "__main__":
    sys.exit(main())
