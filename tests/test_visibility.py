"""Visibility (Eq. 4.1): what the robot's camera sees of each object, and its calibration."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sklearn.mixture import GaussianMixture

from conftest import make_scene
from mentalsim import visibility
from mentalsim.app.cli.main import main
from mentalsim.catalogue import BUILTIN_TYPES, Shape
from mentalsim.errors import CalibrationError, SceneError
from mentalsim.scenarios import BUILTIN_SCENARIOS, load_scenario, scenario_from_dict
from mentalsim.scene import parse_scene
from mentalsim.simulation import Physics
from mentalsim.visibility import (
    GaussianMixtureDensity,
    VisibilityCalibration,
    fit_mixture,
    load_calibration,
    shipped_calibration,
    visibility_ratios,
    visible_points,
)

TABLE = {
    "name": "table",
    "workspace_lo": [0.5, -0.4, 0.7],
    "workspace_hi": [1.1, 0.4, 1.3],
    "gripper_start": [0.2, 0.0, 1.0],
    "statics": [{"centre": [0.8, 0.0, 0.675], "half_extents": [0.3, 0.4, 0.025]}],
}


@pytest.fixture
def table(tmp_path):
    """A user scenario file (a table, default camera) and a scene on it."""
    (tmp_path / "table.json").write_text(json.dumps(TABLE))
    scene = {
        "scenario": "table.json",
        "objects": [
            {"id": "can", "type": "can", "position": [0.7, 0.1, 0.7425]},
            {"id": "salt", "type": "salt_box", "position": [0.9, -0.1, 0.77]},
        ],
    }
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    return tmp_path


def _r_vis(scene, object_id):
    with Physics(scene) as physics:
        return visibility_ratios(physics, scene.scenario.camera)[scene.ids.index(object_id)]


def test_back_projected_points_lie_on_the_box_surfaces():
    scene = make_scene(
        "supermarket",
        ("cornflakes", "cornflakes_box", [1.55, -0.28, 0.7775]),
        ("salt", "salt_box", [1.40, -0.10, 0.7025]),
    )
    with Physics(scene) as physics:
        clouds = visible_points(physics, scene.scenario.camera)
    for obj, cloud in zip(scene.objects, clouds, strict=True):
        assert len(cloud) > 50
        local = Rotation.from_quat(obj.orientation).inv().apply(cloud - obj.position)
        gap = np.abs(np.abs(local) - np.array(obj.type.shape.size) / 2).min(axis=1)
        assert gap.max() < 5e-4


def test_object_hidden_behind_another_scores_lower_r_vis_than_in_the_open():
    can = {"id": "can", "type": "can", "position": [1.62, -0.2, 0.675]}
    alone = parse_scene({"scenario": "supermarket", "objects": [can]})
    ratios = []
    for y in (-0.28, -0.2):  # a cornflakes box broadside in front of the can: half, full cover
        box = {
            "id": "box",
            "type": "cornflakes_box",
            "position": [1.45, y, 0.7775],
            "orientation": [0, 0, 0.7071068, 0.7071068],
        }
        ratios.append(
            _r_vis(parse_scene({"scenario": "supermarket", "objects": [can, box]}), "can")
        )
    half, full = ratios
    assert _r_vis(alone, "can") > 2 * half > 0.0
    assert full == 0.0


def test_rendering_leaves_the_simulation_unchanged(stacked_boxes):
    with Physics(stacked_boxes) as seen, Physics(stacked_boxes) as unseen:
        visibility_ratios(seen, stacked_boxes.scenario.camera)
        seen.settle(stacked_boxes.ids, 0.5)
        unseen.settle(stacked_boxes.ids, 0.5)
        for object_id in stacked_boxes.ids:
            assert np.array_equal(seen.pose(object_id), unseen.pose(object_id))


@pytest.mark.parametrize("covariance_type", ["full", "tied", "diag", "spherical"])
def test_gmm_json_round_trip_gives_the_same_density(covariance_type):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0.3, 0.05, (300, 2)), rng.normal(0.7, 0.1, (200, 2))])
    estimator = GaussianMixture(3, covariance_type=covariance_type, random_state=0).fit(x)
    data = json.loads(json.dumps(GaussianMixtureDensity.from_estimator(estimator).to_dict()))
    mixture = GaussianMixtureDensity.from_dict(data)
    grid = rng.uniform(0.0, 1.0, (50, 2))
    assert np.allclose(mixture.density(grid), np.exp(estimator.score_samples(grid)), rtol=1e-10)


def test_bic_chooses_two_components_for_two_separate_modes():
    rng = np.random.default_rng(1)
    samples = np.concatenate([rng.normal(0.2, 0.02, 400), rng.normal(0.7, 0.03, 600)])
    mixture = fit_mixture(samples, np.random.default_rng(2))
    assert mixture.n_components == 2
    assert mixture.density([0.2])[0] > 10 * mixture.density([0.45])[0]


def test_shipped_calibrations_are_current_and_cover_the_published_object_sets():
    for scenario in BUILTIN_SCENARIOS.values():
        calibration = shipped_calibration(scenario)
        assert calibration is not None, (
            f"recalibrate {scenario.name}: its camera or geometry changed"
        )
        for name in scenario.object_set:
            assert calibration.covers(BUILTIN_TYPES[name])
            assert calibration.rho(BUILTIN_TYPES[name], 0.6) > 0.0


def test_calibration_command_works_on_a_user_scenario_with_few_placements(table, capsys):
    out = table / "table_visibility.json"
    args = ["--types", "can,salt_box", "--placements", "12", "--out", str(out)]
    assert main(["calibrate-visibility", "--scenario", str(table / "table.json"), *args]) == 0
    calibration = VisibilityCalibration.load(out)
    assert calibration.covers(BUILTIN_TYPES["can"]) and calibration.covers(
        BUILTIN_TYPES["salt_box"]
    )
    assert calibration.types["can"].placements == 12
    capsys.readouterr()
    assert main(["features", str(table / "scene.json"), "--visibility", str(out), "--json"]) == 0
    features = json.loads(capsys.readouterr().out)
    assert len(features["values"]) == len(features["names"]) == 23 * 2 + 17


def test_missing_types_are_calibrated_on_demand_and_then_read_from_the_cache(table, monkeypatch):
    scenario = load_scenario("table.json", table)
    cache = table / "cache"
    first = load_calibration(scenario, [BUILTIN_TYPES["can"]], cache_dir=cache, placements=12)
    assert visibility.cache_path(scenario, cache).is_file()

    def no_calibration(*args, **kwargs):
        raise AssertionError("calibrated again instead of reading the cache")

    monkeypatch.setattr(visibility, "calibrate", no_calibration)
    again = load_calibration(scenario, [BUILTIN_TYPES["can"]], cache_dir=cache)
    assert again.types["can"] == first.types["can"]


def test_a_calibration_that_cannot_be_cached_is_still_used(table, tmp_path):
    """R10: in a container whose working directory is not writable the cache write raised
    PermissionError after the whole calibration, and the job failed."""
    scenario = load_scenario("table.json", table)
    blocked = tmp_path / "var"
    blocked.write_text("a file where the cache directory would be")  # unwritable, even as root
    calibration = load_calibration(
        scenario, [BUILTIN_TYPES["can"]], cache_dir=blocked / "visibility", placements=12
    )
    assert calibration.types["can"].placements == 12


def test_without_compute_a_missing_type_is_refused_naming_the_command_that_calibrates_it(
    tmp_path, monkeypatch, capsys
):
    """S3: the API's lookup (``compute=False``) calibrates nothing; the command it names makes
    the calibration it then finds."""
    monkeypatch.setenv("MENTALSIM_CACHE", str(tmp_path))
    logistics, types = (
        BUILTIN_SCENARIOS["logistics"],
        [BUILTIN_TYPES["dhl_box"], BUILTIN_TYPES["can"]],
    )
    command = "`mentalsim calibrate-visibility --scenario logistics --types can`"
    with pytest.raises(CalibrationError, match=re.escape(command)):
        load_calibration(logistics, types, compute=False)
    assert not tmp_path.joinpath("visibility").exists()
    calibrate = command.strip("`").split()[1:] + ["--placements", "12"]
    assert main(calibrate) == 0
    found = load_calibration(logistics, types, compute=False)
    assert found.types["can"].placements == 12 and found.covers(BUILTIN_TYPES["dhl_box"])


def test_a_reshaped_type_in_the_cache_never_shadows_the_genuine_types_shipped_entry(tmp_path):
    """S3: the cache's ``dhl_box`` is a re-shaped box; the genuine one still gets its shipped
    entry, also next to a type that only the cache has."""
    logistics, can = BUILTIN_SCENARIOS["logistics"], BUILTIN_TYPES["can"]
    genuine = BUILTIN_TYPES["dhl_box"]
    reshaped = dataclasses.replace(genuine, shape=Shape("box", (0.3, 0.1, 0.25)))
    load_calibration(logistics, [reshaped, can], cache_dir=tmp_path, placements=12)
    found = load_calibration(logistics, [genuine, can], cache_dir=tmp_path, compute=False)
    assert found.types["dhl_box"] == shipped_calibration(logistics).types["dhl_box"]
    assert found.types["can"].placements == 12


def test_a_file_that_is_no_calibration_is_refused_in_one_line(table, capsys):
    (table / "bad.json").write_text('{"format": "something else"}')
    assert (
        main(["features", str(table / "scene.json"), "--visibility", str(table / "bad.json")]) == 2
    )
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "not a visibility calibration" in error
    with pytest.raises(CalibrationError):
        visibility.calibrate(
            load_scenario("table.json", table), [BUILTIN_TYPES["can"]], placements=3
        )


def test_user_scenario_camera_comes_from_its_json_or_a_default_view_of_the_workspace():
    camera = {"position": [0.0, 0.0, 2.0], "target": [0.8, 0.0, 0.7], "fov": 40, "width": 64}
    given = scenario_from_dict({**TABLE, "camera": camera}).camera
    assert (given.position, given.fov, given.width, given.height) == (
        (0.0, 0.0, 2.0),
        40.0,
        64,
        120,
    )
    default = scenario_from_dict(TABLE).camera
    assert default.target == (0.8, 0.0, 0.7)  # the middle of the workspace floor
    assert default.position[0] < 0.5 and default.position[2] > 1.3  # on the robot's side, above
    with pytest.raises(SceneError, match="fov"):
        scenario_from_dict({**TABLE, "camera": {**camera, "fov": 0}})
