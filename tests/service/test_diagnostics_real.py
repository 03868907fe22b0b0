"""Diagnostics on a field a real registration recovered (SimpleITK demons), read right and read wrong.

The case is the analytic affine one with a smooth image (tests/benchmarks/test_client.py), so
demons has something to find; its field is imperfect, as real fields are."""
import numpy as np
import pytest
import SimpleITK as sitk

from service.diagnostics import assess
from service.ingest import Declared
from solver.bundle import BundleReader, write_bundle
from solver.fields import ras_to_lps
from solver.scoring import CaseTruth
from tests.factories import smooth_affine_case


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    from benchmarks import methods

    p = write_bundle(tmp_path_factory.mktemp("real") / "c.h5", smooth_affine_case("real-1"))
    with BundleReader(p) as r:
        truth = CaseTruth.from_bundle(r)
        ref, dfm = (r.grid.to_sitk(r.array(k).astype(np.float32)) for k in ("reference/image", "deformed/image"))
    res = methods.run("demons", ref, dfm, {"iterations": 40, "levels": 2})
    return truth, sitk.GetArrayFromImage(res.field).astype(np.float64)


def test_the_real_field_is_a_real_registration(real):
    truth, f = real
    a = assess(truth, f, Declared())
    assert a.declared_eps < 0.6 * a.zero_eps  # it registers ...
    assert a.declared_eps > 0.02  # ... imperfectly (the exact inverse scores about 1e-6 here)


def test_correct_real_field_raises_no_warning(real):
    truth, f = real
    assert assess(truth, f, Declared()).warnings == []


@pytest.mark.parametrize("how, declared, code", [
    ("declared forward", Declared(convention="forward"), "convention_suspected"),
    ("negated", Declared(), "sign_flip_suspected"),
    ("declared frame=ras", Declared(frame="ras"), "frame_suspected"),
])
def test_each_wrong_reading_of_a_real_field_names_its_mistake(real, how, declared, code):
    truth, f = real
    stored = -f if how == "negated" else f
    canonical = ras_to_lps(stored) if declared.frame == "ras" else stored  # what ingest makes of the declaration
    a = assess(truth, canonical, declared)
    codes = [w["code"] for w in a.warnings]
    assert code in codes, (how, a.readings, a.warnings)
    best = min(a.readings, key=lambda r: r["eps_abs_mean"])
    assert best["code"] == code  # the best reading is the one undoing the mistake
    assert best["eps_abs_mean"] == pytest.approx(assess(truth, f, Declared()).declared_eps, rel=1e-6)
    if a.declared_eps > a.zero_eps:
        assert codes[0] == "worse_than_zero" and f"{a.declared_eps:.2f} mm against {a.zero_eps:.2f} mm" in \
            a.warnings[0]["message"]
