"""Child process of :mod:`service.ingest.itk_sandbox`: ITK reads an image header, nothing else.

Runs as a script (``python -I _itk_child.py MEM_BYTES CPU_S SUFFIX``) with the header bytes on
stdin; the limits are set before SimpleITK is imported. Prints one JSON object on stdout.
"""
import json
import os
import resource
import sys
import tempfile


def main() -> int:
    mem, cpu, suffix = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
    data = sys.stdin.buffer.read()
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    with tempfile.TemporaryDirectory(prefix="physreg-itk-") as d:
        path = os.path.join(d, "header" + suffix)
        with open(path, "wb") as f:
            f.write(data)
        reader = sitk.ImageFileReader()
        reader.SetFileName(path)
        try:
            reader.ReadImageInformation()
        except RuntimeError as exc:
            print(json.dumps({"error": str(exc).strip().splitlines()[-1][:200]}))
            return 0
        print(json.dumps({"size": list(reader.GetSize()), "spacing": list(reader.GetSpacing()),
                          "origin": list(reader.GetOrigin()), "direction": list(reader.GetDirection())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
