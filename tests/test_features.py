"""Scene features (Table 1): complete, named by label slot, physically meaningful, stable."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import make_scene
from mentalsim.cli import main
from mentalsim.errors import CalibrationError
from mentalsim.features import feature_names, scene_features
from mentalsim.scene import parse_scene
from mentalsim.visibility import shipped_calibration

_ROW = [  # objects standing apart on the container floor, 0.5 m between centres
    ("box_a", "dhl_box", [2.6, -0.75, 0.309]),
    ("barrel_a", "barrel", [2.6, -0.25, 0.281]),
    ("bottle_a", "detergent_bottle", [2.6, 0.25, 0.26]),
    ("box_b", "dhl_box", [3.2, -0.75, 0.309]),
    ("barrel_b", "barrel", [3.2, -0.25, 0.281]),
    ("bottle_b", "detergent_bottle", [3.2, 0.25, 0.26]),
]


def _by_name(features):
    return dict(zip(features.names, features.values, strict=True))


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_feature_vector_has_23n_plus_17p_values(n):
    features = scene_features(make_scene("logistics", *_ROW[:n]))
    p = n * (n - 1) // 2
    assert features.values.shape == (23 * n + 17 * p,)
    assert len(features.names) == len(set(features.names)) == len(features.values)
    assert np.all(np.isfinite(features.values))


def test_four_objects_give_the_papers_194_features(stacked_boxes):
    assert len(scene_features(stacked_boxes).values) == 194
    assert len(feature_names(4)) == 194


def test_names_come_from_label_slots_so_scenes_of_one_object_set_share_them():
    first = scene_features(make_scene("logistics", *_ROW[:3]))
    renamed = [(f"other_{i}", t, p) for i, t, p in _ROW[:3]]
    second = scene_features(make_scene("logistics", *renamed))
    assert first.names == second.names
    assert "obj0.pose.x" in first.names and "obj0-obj1.avs.above" in first.names
    assert first.slots == {"obj0": "box_a", "obj1": "bottle_a", "obj2": "barrel_a"}
    assert second.slots["obj0"] == "other_box_a"


def test_same_scene_twice_gives_identical_features(stacked_boxes):
    first, second = scene_features(stacked_boxes), scene_features(stacked_boxes)
    assert first.names == second.names
    assert np.array_equal(first.values, second.values)


def test_stacked_boxes_touch_with_the_top_boxs_weight_and_separate_objects_do_not(stacked_boxes):
    features = _by_name(scene_features(stacked_boxes))
    # slots: obj0 = bottom box (lower first), obj1 = top box, obj2 = bottle, obj3 = barrel
    assert features["obj0-obj1.contact.force"] == pytest.approx(0.25 * 9.8, rel=0.05)
    normal = [features[f"obj0-obj1.contact.normal.{a}"] for a in "xyz"]
    assert np.allclose(normal, [0.0, 0.0, -1.0], atol=0.01)  # from the top box to the bottom
    assert features["obj0-obj1.contact.point.z"] == pytest.approx(0.458, abs=0.005)
    for pair in ("obj0-obj2", "obj0-obj3", "obj2-obj3", "obj1-obj2"):
        contact = [v for k, v in features.items() if k.startswith(f"{pair}.contact.")]
        assert contact == [0.0] * 7


def test_stacked_boxes_are_below_and_above_each_other_in_the_avs_features(stacked_boxes):
    features = _by_name(scene_features(stacked_boxes))
    assert features["obj0-obj1.avs.below"] > 0.9  # the bottom box is below the top box
    assert features["obj0-obj1.avs.above"] < 0.05
    # bottle (obj2) at y = -0.4 and barrel (obj3) at y = +0.4, both behind the boxes
    assert features["obj2-obj3.avs.right_of"] > 0.9
    assert features["obj0-obj2.avs.in_front_of"] > features["obj0-obj2.avs.behind"]


def test_free_space_is_the_gap_to_the_nearest_object():
    scene = make_scene(
        "logistics",
        ("a", "dhl_box", [2.8, 0.0, 0.309]),
        ("b", "dhl_box", [2.8, 0.226, 0.309]),  # 0.1 m gap between the 0.126 m wide boxes
        ("c", "barrel", [3.5, 0.0, 0.281]),
    )
    features = _by_name(scene_features(scene))
    assert features["obj0.free_space"] == pytest.approx(0.1, abs=0.002)
    assert features["obj2.free_space"] == pytest.approx(3.5 - 0.082 - 2.8 - 0.186, abs=0.002)


def test_bounding_boxes_of_a_box_turned_a_quarter_about_z():
    scene = parse_scene(
        {
            "scenario": "logistics",
            "objects": [
                {
                    "id": "box",
                    "type": "dhl_box",
                    "position": [2.8, 0.0, 0.309],
                    "orientation": [0, 0, 0.7071068, 0.7071068],
                },
                {"id": "barrel", "type": "barrel", "position": [3.4, 0.0, 0.281]},
            ],
        }
    )
    features = _by_name(scene_features(scene))
    aabb = [features[f"obj0.aabb.{a}"] for a in "xyz"]
    obb = [features[f"obj0.obb.{a}"] for a in "xyz"]
    assert np.allclose(aabb, [0.126, 0.372, 0.298], atol=1e-3)
    assert np.allclose(obb, [0.372, 0.126, 0.298])
    assert features["obj0.pose.yaw"] == pytest.approx(np.pi / 2, abs=1e-3)
    assert np.allclose(
        [features[f"obj1.aabb.{a}"] for a in "xyz"], [0.164, 0.164, 0.242], atol=1e-3
    )


def test_features_command_prints_names_and_values_as_json(capsys):
    assert main(["features", "examples/supermarket_scene.json", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["names"]) == len(report["values"]) == 194
    assert report["slots"]["obj0"] == "cornflakes"
    assert main(["features", "examples/supermarket_scene.json"]) == 0
    table = capsys.readouterr().out
    assert "obj0-obj1.avs.in_front_of" in table and "obj3.rho_vis" in table


def test_features_command_reports_a_missing_scene_in_one_line(capsys):
    assert main(["features", "no_such_scene.json"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_a_calibration_of_another_scenario_is_refused(stacked_boxes):
    supermarket = shipped_calibration(
        make_scene("supermarket", ("c", "can", [1.5, 0, 0.675])).scenario
    )
    with pytest.raises(CalibrationError, match="another camera or geometry"):
        scene_features(stacked_boxes, visibility=supermarket)
