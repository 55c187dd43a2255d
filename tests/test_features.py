"""Scene features (Table 1): complete, named by label slot, physically meaningful, stable."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import make_scene
from mentalsim.app.cli.main import main
from mentalsim.errors import CalibrationError, FeatureError
from mentalsim.features import ENCODINGS, encoding_of, feature_names, scene_features
from mentalsim.generation import generate_scenes
from mentalsim.ranking import RPCRanker
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import parse_scene
from mentalsim.sequencing import decide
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
def test_the_paper_encoding_still_has_23n_plus_17p_values(n):
    features = scene_features(make_scene("logistics", *_ROW[:n]), encoding="paper")
    p = n * (n - 1) // 2
    assert features.values.shape == (23 * n + 17 * p,)
    assert len(features.names) == len(set(features.names)) == len(features.values)
    assert np.all(np.isfinite(features.values))
    assert features.encoding == "paper"


@pytest.mark.parametrize("n", [2, 4, 6])
def test_the_linear_encoding_has_17n_plus_18p_values(n):
    features = scene_features(make_scene("logistics", *_ROW[:n]), encoding="linear")
    p = n * (n - 1) // 2
    assert features.values.shape == (17 * n + 18 * p,)
    assert len(features.names) == len(set(features.names)) == len(features.values)
    assert np.all(np.isfinite(features.values))
    assert features.encoding == "linear"


def test_an_unknown_encoding_is_refused_naming_the_allowed_ones(stacked_boxes):
    with pytest.raises(FeatureError, match="unknown feature encoding 'euler': .* paper, linear"):
        scene_features(stacked_boxes, encoding="euler")
    with pytest.raises(FeatureError, match="paper, linear"):
        feature_names(4, "euler")


def test_feature_names_tell_their_encoding_and_object_count():
    for encoding in ENCODINGS:
        for n in (1, 2, 4, 7):
            assert encoding_of(feature_names(n, encoding)) == encoding
    assert feature_names(4, "paper") != feature_names(4, "linear")
    with pytest.raises(FeatureError, match="of no encoding"):
        encoding_of(["f0", "f1"])
    with pytest.raises(FeatureError, match="of no encoding"):
        encoding_of(feature_names(4, "paper")[:-1])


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


def _turned_box(angle: float, axis=(0.0, 0.0, 1.0)):
    """A DHL box upright on the container floor, turned by ``angle`` about a world axis (for
    the vertical one it stays upright), and a barrel far from it."""
    axis = np.asarray(axis) * np.sin(angle / 2)
    return parse_scene(
        {
            "scenario": "logistics",
            "objects": [
                {"id": "box", "type": "dhl_box", "position": [2.8, 0.0, 0.309],
                 "orientation": [*axis, np.cos(angle / 2)]},
                {"id": "barrel", "type": "barrel", "position": [3.5, 0.5, 0.281]},
            ],
        }
    )  # fmt: skip


def _orientation(scene, encoding="linear"):
    names = ("second_moment.xx", "second_moment.yy", "second_moment.zz", "second_moment.xy",
             "second_moment.xz", "second_moment.yz") if encoding == "linear" else (
             "pose.roll", "pose.pitch", "pose.yaw")  # fmt: skip
    features = _by_name(scene_features(scene, encoding=encoding))
    return np.array([features[f"obj0.{name}"] for name in names])


def test_a_box_turned_by_2pi_minus_eps_and_by_eps_has_nearly_the_same_orientation_features():
    eps = 0.01
    near_zero = [_orientation(_turned_box(a)) for a in (eps, 2 * np.pi - eps)]
    near_half = [_orientation(_turned_box(a)) for a in (np.pi - eps, np.pi + eps)]
    square = 0.372**2 / 4  # the box's largest second moment, m^2
    for first, second in (near_zero, near_half):
        assert np.abs(first - second).max() < 2 * eps * square
    # Euler angles jump by 2 pi where the yaw passes pi
    paper = [_orientation(_turned_box(a), "paper") for a in (np.pi - eps, np.pi + eps)]
    assert abs(paper[0][2] - paper[1][2]) > 6.0


def test_orientations_a_shape_cannot_tell_apart_have_the_same_orientation_features():
    upright = _orientation(_turned_box(0.0))
    np.testing.assert_allclose(_orientation(_turned_box(np.pi)), upright, atol=1e-6)  # half turn
    assert np.abs(_orientation(_turned_box(0.5)) - upright).max() > 1e-3  # not just any turn
    standing = [
        make_scene("logistics", ("barrel", "barrel", [2.8, 0.0, 0.281])),
        parse_scene({"scenario": "logistics", "objects": [{
            "id": "barrel", "type": "barrel", "position": [2.8, 0.0, 0.281],
            "orientation": [0.0, 0.0, np.sin(0.6), np.cos(0.6)]}]}),  # spun about its axis
    ]  # fmt: skip
    spun = [_orientation(scene) for scene in standing]
    np.testing.assert_allclose(spun[0], spun[1], atol=1e-6)


def test_objects_that_do_not_touch_have_contact_indicator_0_and_zero_contact_coordinates(
    stacked_boxes,
):
    features = _by_name(scene_features(stacked_boxes, encoding="linear"))
    for pair in ("obj0-obj2", "obj0-obj3", "obj2-obj3", "obj1-obj2"):
        contact = [v for k, v in features.items() if k.startswith(f"{pair}.contact.")]
        assert len(contact) == 8 and contact == [0.0] * 8
    # the top box lies centred on the bottom one: they touch at the middle of their centres
    assert features["obj0-obj1.contact.touching"] == 1.0
    offset = [features[f"obj0-obj1.contact.offset.{a}"] for a in "xyz"]
    np.testing.assert_allclose(offset, 0.0, atol=0.002)
    normal = [features[f"obj0-obj1.contact.normal.{a}"] for a in "xyz"]
    np.testing.assert_allclose(normal, [0.0, 0.0, -1.0], atol=0.01)
    assert features["obj0-obj1.contact.force"] == pytest.approx(0.25 * 9.8, rel=0.05)


def test_gaps_to_the_open_front_the_nearest_side_edge_and_the_gripper():
    scene = make_scene(
        "logistics",
        ("box", "dhl_box", [2.8, 0.7, 0.309]),  # 0.372 m deep, 0.126 m wide
        ("barrel", "barrel", [3.5, -0.2, 0.281]),  # 0.164 m across
    )
    features = _by_name(scene_features(scene, encoding="linear"))
    assert features["obj0.to_front"] == pytest.approx(2.8 - 0.186 - 2.1, abs=0.002)
    assert features["obj0.to_side"] == pytest.approx(1.065 - 0.7 - 0.063, abs=0.002)
    assert features["obj1.to_side"] == pytest.approx(1.065 - 0.2 - 0.082, abs=0.002)
    gripper = np.linalg.norm(np.subtract([2.8, 0.7, 0.309], [1.85, 0.0, 0.75]))
    assert features["obj0.to_gripper.distance"] == pytest.approx(gripper, abs=0.002)


def _affine_copies(values: np.ndarray, names) -> set[tuple[str, str]]:
    """Pairs of columns where one is an affine function of the other over the rows, exactly up
    to rounding: |correlation| within 1e-12 of 1. Copies by definition come within 5e-16;
    physics makes some columns nearly affine (the centre of an object on the floor is half its
    height up: 4e-10). Columns with fewer than 5 distinct values are left out: on a few scenes
    a rare contact makes near-constant columns coincide."""
    rich = [k for k in range(values.shape[1]) if len(np.unique(values[:, k])) >= 5]
    correlation = np.corrcoef(values[:, rich].T)
    first, second = np.triu_indices(len(rich), k=1)
    copies = 1 - np.abs(correlation[first, second]) < 1e-12
    pairs = zip(first[copies], second[copies], strict=True)
    return {(names[rich[i]], names[rich[j]]) for i, j in pairs}


def test_no_two_linear_encoding_columns_are_identical_or_affine_copies_over_generated_scenes():
    for name in ("logistics", "supermarket"):
        scenes = [
            variant
            for group in generate_scenes(BUILTIN_SCENARIOS[name], 4, seed=0, variants=3)
            for variant in group
        ]
        linear = [scene_features(scene, encoding="linear") for scene in scenes]
        values = np.array([f.values for f in linear])
        assert _affine_copies(values, linear[0].names) == set()
        per_object = values[:, : 17 * 4]
        assert (np.ptp(per_object, axis=0) > 0).all()  # no object column is constant
        # the same check finds the paper's vectors to fixed points: copies of the position
        paper = [scene_features(scene, encoding="paper") for scene in scenes]
        copies = _affine_copies(np.array([f.values for f in paper]), paper[0].names)
        assert ("obj0.pose.x", "obj0.to_bottom.x") in copies
        assert ("obj3.to_back.z", "obj3.to_gripper.z") in copies
        assert len(copies) == 4 * 3 * 6  # per object and axis, each two of the four


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_a_model_is_fed_the_features_of_the_encoding_it_was_trained_on(stacked_boxes, encoding):
    rng = np.random.default_rng(0)
    names = feature_names(4, encoding)
    X = rng.normal(size=(40, len(names)))
    Y = np.argsort(rng.random((40, 4)), axis=1) + 1
    model = RPCRanker().fit(X, Y, feature_names=names)
    decision = decide(stacked_boxes, mode="model", champions=lambda key: (1, model))
    assert decision.method == "model"
    assert sorted(decision.sequence) == sorted(stacked_boxes.ids)
