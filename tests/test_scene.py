"""Scene validation: every bad input is refused with a message naming the problem."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mentalsim.errors import SceneError
from mentalsim.planner import plan
from mentalsim.scene import load_scene, parse_scene


def _scene(**override):
    obj = {
        "id": "box",
        "type": "dhl_box",
        "position": [2.8, 0.0, 0.309],
        "orientation": [0, 0, 0, 1],
    }
    obj.update(override)
    return {"scenario": "logistics", "objects": [obj]}


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_scene(type="piano"), "unknown object type 'piano'"),
        (_scene(position=[2.8, float("nan"), 0.309]), "position[1] must be finite"),
        (_scene(position=[2.8, 0.0, 1e6]), "is absurd"),
        (_scene(position=[2.8, "0", 0.309]), "position[1] must be a number"),
        (_scene(position=[2.8, 0.0]), "position must be a list of 3 numbers"),
        (_scene(orientation=[0, 0, 0, 2]), "unit quaternion"),
        (_scene(position=[1.0, 0.0, 0.309]), "outside the logistics workspace"),
        (_scene(id=""), "id must be a non-empty string"),
        ({"scenario": "moon", "objects": []}, "unknown scenario 'moon'"),
        ({"scenario": "logistics", "objects": []}, "non-empty list"),
        ([], "must be a JSON object"),
        (_scene(shape="box", size=[0.1, -0.2, 0.1], mass=1), "size[1] must be in"),
        (_scene(shape="cylinder", radius=0.1, height=0.2, mass=0), "mass must be in"),
        (_scene(shape="sphere", mass=1), "shape must be 'box', 'cylinder' or 'mesh'"),
    ],
)
def test_invalid_scene_is_refused_with_a_message_naming_the_problem(data, message):
    with pytest.raises(SceneError, match=None) as error:
        parse_scene(data)
    assert message in str(error.value)


def test_duplicate_ids_are_refused():
    data = _scene()
    data["objects"].append(dict(data["objects"][0], position=[3.5, 0.0, 0.309]))
    with pytest.raises(SceneError, match="duplicate object id 'box'"):
        parse_scene(data)


def test_more_objects_than_supported_are_refused():
    objects = [
        {"id": f"can{i}", "type": "can", "position": [2.3 + 0.1 * i, 0.0, 0.2025]}
        for i in range(13)
    ]
    with pytest.raises(SceneError, match="13 objects; at most 12"):
        parse_scene({"scenario": "logistics", "objects": objects})


def test_interpenetrating_objects_are_refused_when_the_physics_is_built():
    data = _scene()
    data["objects"].append({"id": "box2", "type": "dhl_box", "position": [2.9, 0.0, 0.309]})
    with pytest.raises(
        SceneError, match="'box2' interpenetrates object 'box'|'box' interpenetrates"
    ):
        plan(parse_scene(data))


def test_touching_objects_are_accepted():
    data = _scene()
    data["objects"].append({"id": "box2", "type": "dhl_box", "position": [2.8, 0.0, 0.608]})
    assert plan(parse_scene(data)).sequence is not None


def test_explicit_shapes_and_user_scenario_files_load(tmp_path):
    scenario = {
        "name": "table",
        "workspace_lo": [0.5, -0.5, 0.0],
        "workspace_hi": [1.5, 0.5, 1.0],
        "gripper_start": [0.2, 0.0, 0.3],
        "statics": [{"centre": [1.0, 0.0, -0.05], "half_extents": [2.0, 2.0, 0.05]}],
    }
    (tmp_path / "table.json").write_text(json.dumps(scenario))
    scene = {
        "scenario": "table.json",
        "objects": [
            {
                "id": "brick",
                "shape": "box",
                "size": [0.2, 0.1, 0.05],
                "mass": 1.0,
                "position": [1.0, 0.0, 0.025],
            },
            {
                "id": "tin",
                "shape": "cylinder",
                "radius": 0.03,
                "height": 0.1,
                "mass": 0.2,
                "position": [1.0, 0.3, 0.05],
            },
        ],
    }
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    loaded = load_scene(path)
    assert loaded.scenario.name == "table"
    assert sorted(plan(loaded).sequence) == ["brick", "tin"]


@pytest.mark.integration  # the CLI in a process
def test_cli_reports_a_bad_scene_file_in_one_line_without_traceback(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"scenario": "logistics", "objects": [')
    run = subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "plan", str(path)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert "is not valid JSON" in run.stderr
    assert "Traceback" not in run.stderr


def test_mesh_object_is_loaded_with_trimesh_and_planned(tmp_path):
    import trimesh

    trimesh.creation.box(extents=[0.2, 0.15, 0.1]).export(tmp_path / "brick.obj")
    data = {
        "scenario": "logistics",
        "objects": [
            {"id": "brick", "shape": "mesh", "mesh": "brick.obj", "mass": 0.5,
             "position": [2.8, 0.0, 0.21]},
            {"id": "box", "type": "dhl_box", "position": [3.3, 0.5, 0.309]},
        ],
    }  # fmt: skip
    (tmp_path / "scene.json").write_text(json.dumps(data))
    scene = load_scene(tmp_path / "scene.json")
    brick = scene.object("brick").type.shape
    assert brick.kind == "mesh"
    assert brick.volume == pytest.approx(0.2 * 0.15 * 0.1, rel=1e-6)
    assert sorted(plan(scene).sequence) == ["box", "brick"]


def test_missing_mesh_file_is_refused_with_its_path(tmp_path):
    data = _scene(shape="mesh", mesh="nowhere.obj", mass=1.0)
    with pytest.raises(SceneError, match="mesh file .*nowhere.obj.* not found"):
        parse_scene(data, base_dir=tmp_path)
