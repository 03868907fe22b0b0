"""Scene model: defaults, round trips, and clear validation errors."""
import json

import pytest
from pydantic import ValidationError

from solver.scene import Scene, SceneError


def test_defaults_resolve_and_round_trip(tmp_path):
    s = Scene(case_id="c1")
    d = s.resolved()
    for key in ("suite", "case_id", "split", "visibility"):
        assert key in d
    assert d["load"]["kind"] in ("surface", "pressure") and "scale" in d["load"]
    assert d["grid"]["origin"] is not None  # resolved, so a rebuild does not depend on defaults
    assert Scene.model_validate(json.loads(json.dumps(d))) == s
    for ext in (".yaml", ".json"):
        p = s.save(tmp_path / f"scene{ext}")
        assert Scene.from_file(p) == s
    # paper materials
    assert (s.materials[3].E_kPa, s.materials[3].nu) == (40.0, 0.4)
    assert (s.materials[1].E_kPa, s.materials[1].nu) == (1.0, 0.35)
    assert s.materials[8].role == "rigid"


def test_instance_load_is_the_field():
    s = Scene(case_id="c1", load={"kind": "pressure", "bladder_pressure_kPa": 0.5, "scale": 2})
    assert s.load.kind == "pressure" and s.load.scale == 2.0


def _err(**kw) -> str:
    with pytest.raises(ValidationError) as e:
        Scene.model_validate({"case_id": "c", **kw})
    return str(e.value)


def test_validation_errors_name_the_field():
    assert "materials.3.nu" in _err(materials={3: {"name": "prostate", "E_kPa": 40, "nu": 0.5}})
    assert "E_kPa" in _err(materials={3: {"name": "prostate", "E_kPa": -1, "nu": 0.4}})
    assert "split" in _err(split="validation")
    assert "visibility" in _err(visibility="secret")
    assert "power of two" in _err(mesh={"coarse_voxels": 6})
    assert "coarse to fine" in _err(mesh={"levels": [0.5, 1.0]})
    assert "grid size" in _err(grid={"size": [2, 40, 40]})
    assert "orthonormal" in _err(grid={"size": [8, 8, 8], "direction": [1, 0, 0, 0, 2, 0, 0, 0, 1]})
    assert "load" in _err(load={"kind": "gravity"})
    assert "bladder_pressur" in _err(load={"kind": "pressure", "bladder_pressur": 1.0})  # typo: extra field
    assert "case_id" in _err(case_id="")
    assert "prostate" in _err(anatomy={"kind": "imported", "labels_path": "a", "image_path": "b",
                                       "label_names": {1: "liver"}})


def test_scene_file_errors_are_clear(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("case_id: x\nload:\n  kind: pressure\n  scale: -1\n")
    with pytest.raises(SceneError) as e:
        Scene.from_file(p)
    msg = str(e.value)
    assert "bad.yaml" in msg and "load.pressure.scale" in msg and "-1" in msg
    p.write_text("case_id: [unclosed\n")
    with pytest.raises(SceneError, match="not valid YAML"):
        Scene.from_file(p)
    with pytest.raises(SceneError, match="cannot read"):
        Scene.from_file(tmp_path / "missing.yaml")
    p.write_text("- just\n- a list\n")
    with pytest.raises(SceneError, match="mapping"):
        Scene.from_file(p)


def test_build_command_reports_an_invalid_scene(tmp_path, capsys):
    import argparse

    from solver.pipeline import build_command
    p = tmp_path / "s.yaml"
    p.write_text("case_id: x\nmaterials: {3: {name: prostate, E_kPa: 40, nu: 0.55}}\n")
    rc = build_command(argparse.Namespace(scene=str(p), out=str(tmp_path / "out"), json=True))
    err = capsys.readouterr()
    assert rc == 2 and err.out == ""
    assert "s.yaml" in err.err and "materials.3.nu" in err.err and "0.55" in err.err
    assert not (tmp_path / "out").exists()
