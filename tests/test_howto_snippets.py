"""The "How to submit" guide's snippets run as written, on a small real case served by a live server.

Every fenced block tagged ``python howto-test`` in docs/howto.md is executed: ``name=setup`` once
(it downloads the case's files over HTTP and defines ``submit``), every other one in a fresh
directory holding those files. Each tool snippet uploads what it wrote; the test waits for the
score and checks it:
- registrations (demons, elastix, ANTs) beat the zero field in the prostate;
- conversions (VoxelMorph/MONAI voxel flow, NiftyReg RAS field), fed the case's known inverse field
  in the tool's own layout, score what that field scores uploaded directly (mm, LPS, .npy).
A snippet whose tool (``needs=``) is not installed is skipped, saying which package to install.
"""
from __future__ import annotations

import importlib
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service.browser import REPO, live_server

GUIDE = REPO / "docs" / "howto.md"
BLOCK = re.compile(r"^```python howto-test([^\n]*)\n(.*?)^```", re.S | re.M)
CASE = "howto-c00-exp1"
REGISTRATIONS = ("demons", "elastix", "ants")
CONVERSIONS = ("voxelmorph", "niftyreg")
pytestmark = pytest.mark.filterwarnings("ignore:builtin type .* has no __module__ attribute")  # SWIG (itk)
NEEDS = {"itk": ("itk-elastix", "elastix_registration_method"), "ants": ("antspyx", "registration")}


def snippets() -> dict[str, tuple[str, dict]]:
    """{name: (code, attributes)} of the guide's tested blocks, in their order."""
    out = {}
    for attrs, code in BLOCK.findall(GUIDE.read_text(encoding="utf-8")):
        kv = dict(a.split("=", 1) for a in attrs.split())
        out[kv["name"]] = (code, kv)
    return out


def test_the_guide_has_a_tested_snippet_per_tool():
    assert list(snippets()) == ["setup", *REGISTRATIONS, *CONVERSIONS]


def _tiny_case(root: Path) -> Path:
    from solver.pipeline import build_case
    from solver.scene import GridSpec, MeshSettings, Scene

    sc = Scene(case_id=CASE, suite="howto", grid=GridSpec(size=(48, 36, 44), spacing=(4.0, 4.0, 4.0)),
               mesh=MeshSettings(coarse_voxels=4, levels=[1.0], box_margin_mm=16.0))
    return build_case(sc, root / "cases", progress=False)


def _scores(url: str, sid: int, timeout: float = 300) -> dict:
    t_end = time.monotonic() + timeout
    while True:
        body = httpx.get(f"{url}/api/v1/submissions/{sid}", timeout=30).json()
        if body["status"] in ("scored", "failed"):
            assert body["status"] == "scored", body["error"]
            return body["scores"]
        assert time.monotonic() < t_end, f"submission {sid} not scored in {timeout} s"
        time.sleep(0.5)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(url, setup namespace, work dir with the downloaded files, bundle path) of a live server."""
    data = tmp_path_factory.mktemp("howto")
    bundle = _tiny_case(data)
    with live_server(data) as (url, env):
        out = subprocess.run([sys.executable, "-m", "physreg", "admin", "create-team", "howto-lab"], cwd=REPO,
                             env=env, capture_output=True, text=True, timeout=120, check=True).stdout
        token = re.search(r"prb_\S+", out).group(0)
        work = tmp_path_factory.mktemp("downloads")
        old, cwd = {k: os.environ.get(k) for k in ("PHYSREG_URL", "PHYSREG_TOKEN", "PHYSREG_CASE")}, os.getcwd()
        os.environ.update(PHYSREG_URL=url, PHYSREG_TOKEN=token, PHYSREG_CASE=CASE)
        os.chdir(work)
        try:
            ns: dict = {"__name__": "howto_setup"}
            exec(compile(snippets()["setup"][0], f"{GUIDE}:setup", "exec"), ns)
        finally:
            os.chdir(cwd)
        try:
            yield url, ns, work, bundle
        finally:
            for k, v in old.items():
                os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def _run(name: str, served, tmp_path: Path, monkeypatch) -> dict:
    """Execute one snippet in a fresh directory with the case's files; returns its namespace."""
    code, attrs = snippets()[name]
    if "needs" in attrs:
        package, attr = NEEDS[attrs["needs"]]
        try:
            mod = importlib.import_module(attrs["needs"])
            getattr(mod, attr)
        except (ImportError, AttributeError):
            pytest.skip(f"{package} is not installed (pip install -e '.[tools]'): the {name} snippet needs it")
    _, setup, work, _ = served
    for f in work.iterdir():
        shutil.copy(f, tmp_path / f.name)
    monkeypatch.chdir(tmp_path)
    ns = dict(setup)
    exec(compile(code, f"{GUIDE}:{name}", "exec"), ns)
    return ns


def _upload_array(served, field: np.ndarray, method: str, directory: Path) -> dict:
    """Scores of ``field`` (Z, Y, X, 3) mm LPS uploaded as .npy through the guide's ``submit``."""
    url, setup, _, _ = served
    path = directory / f"{method}.npy"
    np.save(path, field.astype(np.float32))
    return _scores(url, setup["submit"](str(path), method))


@pytest.fixture(scope="module")
def zero_scores(served, tmp_path_factory):
    from solver.bundle import BundleReader

    with BundleReader(served[3]) as b:
        shape = b.grid.shape
    return _upload_array(served, np.zeros(shape + (3,)), "zero-field", tmp_path_factory.mktemp("zero"))


@pytest.fixture(scope="module")
def known(served, tmp_path_factory):
    """The case's true inverse (Z, Y, X, 3) mm LPS, its grid, and its scores uploaded directly."""
    from solver.bundle import BundleReader

    with BundleReader(served[3]) as b:
        inverse, grid = b.array("truth/inverse"), b.grid
    return inverse, grid, _upload_array(served, inverse, "known-inverse", tmp_path_factory.mktemp("known"))


@pytest.mark.parametrize("name", REGISTRATIONS)
def test_registration_snippet_beats_the_zero_field(name, served, zero_scores, tmp_path, monkeypatch):
    ns = _run(name, served, tmp_path, monkeypatch)
    got = _scores(served[0], ns["sid"])
    err, zero = got["prostate"]["eps_abs"]["mean"], zero_scores["prostate"]["eps_abs"]["mean"]
    assert err < zero, f"{name}: prostate ε {err:.3f} mm, not better than the zero field's {zero:.3f} mm"


def _same_scores(got: dict, want: dict) -> None:
    for region, metrics in want.items():
        for stat in ("mean", "max"):
            assert got[region]["eps_abs"][stat] == pytest.approx(metrics["eps_abs"][stat], abs=1e-4), region


def test_voxelmorph_snippet_converts_a_flow_exactly(served, known, tmp_path, monkeypatch):
    from solver.fields import mm_to_voxel

    inverse, grid, want = known
    flow = mm_to_voxel(inverse, grid).transpose(3, 2, 1, 0)[None]  # (1, 3, X, Y, Z) as a torch flow is laid out
    np.save(tmp_path / "flow.npy", flow.astype(np.float32))
    ns = _run("voxelmorph", served, tmp_path, monkeypatch)
    _same_scores(_scores(served[0], ns["sid"]), want)


def test_niftyreg_snippet_reads_ras_exactly(served, known, tmp_path, monkeypatch):
    import nibabel as nib

    inverse, _, want = known
    header = nib.load(served[2] / "deformed.nii.gz")
    ras = inverse.transpose(2, 1, 0, 3)[:, :, :, None, :] * np.array([-1.0, -1.0, 1.0], np.float32)
    img = nib.Nifti1Image(ras.astype(np.float32), header.affine)  # as reg_transform -disp writes it
    img.header.set_intent("vector")
    nib.save(img, tmp_path / "disp.nii.gz")
    ns = _run("niftyreg", served, tmp_path, monkeypatch)
    _same_scores(_scores(served[0], ns["sid"]), want)
    _same_scores(_scores(served[0], ns["sid_lps"]), want)
    # the check can fail: the RAS file declared LPS scores worse by far
    wrong = _scores(served[0], ns["submit"]("disp.nii.gz", "niftyreg-undeclared", frame="lps"))
    assert wrong["prostate"]["eps_abs"]["mean"] > want["prostate"]["eps_abs"]["mean"] + 0.5
