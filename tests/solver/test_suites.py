"""Suite structure: splits, ids without seeds, drawn loads, skipping existing bundles."""
import pytest

from solver import suites
from solver.scene import PressureLoad


@pytest.mark.parametrize("name", sorted(suites.SUITES))
def test_suite_structure(name):
    spec = suites.SUITES[name]
    scenes = suites.suite_scenes(name)
    per = 2 + len(spec.ladder)
    assert len(scenes) == per * (spec.n_train + spec.n_test) and spec.n_train >= 3 and spec.n_test >= 3
    assert {s.suite for s in scenes if s.split == "train"} == {name}
    assert {s.suite for s in scenes if s.split == "test"} == {f"{name}-test"}
    assert all((s.split == "train") == (s.visibility == "public") for s in scenes)
    assert len({s.case_id for s in scenes}) == len(scenes)
    assert len({s.anatomy.seed for s in scenes}) == spec.n_train + spec.n_test
    assert len({s.seed for s in scenes}) == len(scenes)  # every case its own noise
    for s in scenes:
        assert str(s.anatomy.seed) not in s.case_id and str(s.seed) not in s.case_id
    kinds = [s.load.kind for s in scenes]
    assert kinds.count("pressure") == spec.n_train + spec.n_test
    # loads are drawn per case: no two surface loads of a suite are equal up to their scale
    shapes = [s.load.model_copy(update={"scale": 1.0}) for s in scenes if s.load.kind != "pressure"]
    assert len({l.model_dump_json() for l in shapes}) == len(shapes)
    press = [s.load for s in scenes if isinstance(s.load, PressureLoad)]
    assert len({l.model_dump_json() for l in press}) == len(press)
    assert sorted({s.load.scale for s in scenes if s.tags["experiment"] == "exp1"}) == sorted({1.0, *spec.ladder})


def test_public_split_is_the_same_patients_at_both_resolutions():
    a, b = suites.split_scenes("pelvis-quick", "train"), suites.split_scenes("pelvis-v1", "train")
    assert [(s.anatomy, s.load, s.seed) for s in a] == [(s.anatomy, s.load, s.seed) for s in b]


def test_existing_bundles_are_skipped(tmp_path):
    secret = "x" * 64
    import h5py
    for s in suites.suite_scenes("pelvis-quick", secret):
        p = tmp_path / s.suite / f"{s.case_id}.h5"
        p.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(p, "w") as f:
            if s.visibility == "hidden":
                f.attrs["suite_secret"] = secret
    res = suites.build_suite("pelvis-quick", tmp_path, force=False, progress=False)
    assert len(res["skipped"]) == res["n_cases"] and not res["built"] and not res["failed"]
    assert res["secret_source"] == "existing bundles"
    with pytest.raises(KeyError, match="pelvis-quick"):
        suites.suite_scenes("nope")


def test_unkeyed_hidden_bundles_are_refused(tmp_path):
    d = tmp_path / "pelvis-quick-test"
    d.mkdir()
    (d / "old.h5").write_bytes(b"")
    with pytest.raises(suites.SuiteSecretError, match="no secret"):
        suites.build_suite("pelvis-quick", tmp_path, force=False, progress=False)
