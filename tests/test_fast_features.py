"""The fast feature path (issue 16): reused worlds give the features of a new Physics."""

from __future__ import annotations

import contextlib
import multiprocessing
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from conftest import make_scene
from mentalsim import simulation, visibility
from mentalsim.errors import SceneError
from mentalsim.features import FEATURE_TOLERANCE, physics_features, scene_features
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import load_scene
from mentalsim.simulation import Physics, reused_physics
from mentalsim.visibility import load_calibration

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "logistics_scene.json"


def _fresh(scene, encoding, monkeypatch):
    """The features as before issue 16: a new Physics, settled, and the whole image."""
    calibration = load_calibration(scene.scenario, [o.type for o in scene.objects])
    with monkeypatch.context() as patch, Physics(scene) as physics:
        patch.setattr(visibility, "_window", lambda _, c: (0, 0, c.height, c.width))
        physics.settle(scene.ids)
        return physics_features(physics, calibration, encoding=encoding)


def _close(a, b):
    return np.allclose(a, b, rtol=FEATURE_TOLERANCE.rtol, atol=FEATURE_TOLERANCE.atol)


@pytest.fixture(scope="module")
def scenes():
    """Generated scenes of both scenarios, the README example (its top box sinks 1.6 mm), and
    scenes of other objects, at rest and falling, in an order that switches worlds."""
    logistics, supermarket = (
        [g[0] for g in generate_scenes(BUILTIN_SCENARIOS[name], 3, seed=5, variants=1)]
        for name in ("logistics", "supermarket")
    )
    other = make_scene(
        "logistics", ("a", "dhl_box", [2.8, -0.4, 0.309]), ("b", "barrel", [3.2, 0.3, 0.281])
    )
    dropped = make_scene(  # falls 5 and 3 cm: settling takes tens of steps
        "logistics", ("a", "dhl_box", [2.7, 0.2, 0.359]), ("b", "barrel", [3.3, -0.3, 0.311])
    )
    return [
        logistics[0], supermarket[0], logistics[1], other, load_scene(EXAMPLE), supermarket[1],
        dropped, logistics[2], other, supermarket[2], load_scene(EXAMPLE), dropped,
    ]  # fmt: skip


def test_fast_feature_path_matches_a_fresh_physics_within_tolerance(scenes, monkeypatch):
    for scene in scenes:
        for encoding in ("paper", "linear"):
            fast = scene_features(scene, encoding=encoding)
            fresh = _fresh(scene, encoding, monkeypatch)
            assert _close(fast.values, fresh.values), scene.ids
            simulated = [not name.endswith("rho_vis") for name in fresh.names]
            assert np.allclose(fast.values[simulated], fresh.values[simulated], rtol=0, atol=1e-12)


def test_a_scene_gives_the_same_features_whatever_was_computed_before(scenes):
    first = {id(s): scene_features(s).values for s in scenes}
    for scene in reversed(scenes):
        assert np.array_equal(scene_features(scene).values, first[id(scene)])


def test_a_world_serves_one_thread_at_a_time_and_then_any_thread(scenes):
    scene = scenes[0]

    def take():
        with reused_physics(scene) as physics:
            return physics

    with reused_physics(scene) as first, reused_physics(scene) as second:
        assert second is not first  # in use: a second world is built
    with ThreadPoolExecutor(1) as other:
        assert other.submit(take).result() is first  # the last one given back
    assert len(simulation._WORLDS) <= simulation._MAX_WORLDS


def test_32_threads_computing_features_at_once_get_the_values_of_one_thread(scenes):
    """The threads take worlds from the idle ones, build and give them back all at once."""
    some = scenes[:4]
    expected = [scene_features(s).values for s in some]
    start = threading.Barrier(32)

    def compute(k):
        start.wait()
        return [scene_features(s).values for s in some[k % 2 :: 2]]

    with ThreadPoolExecutor(32) as pool:
        results = list(pool.map(compute, range(32)))
    for k, values in enumerate(results):
        for scene_values, want in zip(values, expected[k % 2 :: 2], strict=True):
            assert np.array_equal(scene_values, want)


def test_a_burst_of_32_threads_queues_for_at_most_four_worlds(scenes):
    """Beyond ``_MAX_WORLDS`` worlds in use a thread waits for one, rather than building its
    own: a loaded API kept building and closing worlds, and served fewer requests per second
    the more it was asked."""
    scene, lock, in_use, seen = scenes[0], threading.Lock(), [0], {"most": 0, "worlds": set()}
    start = threading.Barrier(32)

    def hold(_):
        start.wait()
        with reused_physics(scene) as physics:
            with lock:
                in_use[0] += 1
                seen["most"] = max(seen["most"], in_use[0])
                seen["worlds"].add(id(physics))
            time.sleep(0.02)
            with lock:
                in_use[0] -= 1

    with ThreadPoolExecutor(32) as pool:
        list(pool.map(hold, range(32)))
    assert len(seen["worlds"]) <= simulation._MAX_WORLDS
    assert seen["most"] == simulation._MAX_WORLDS == 4


def test_a_world_is_loaded_only_with_a_scene_of_its_object_types(scenes):
    with Physics(scenes[0]) as physics, pytest.raises(SceneError, match="its scenario and types"):
        physics.load(scenes[3])


def _child_features(scene, queue):
    inherited = len(simulation._WORLDS)
    queue.put((inherited, scene_features(scene).values))


def test_a_child_forked_while_every_world_is_in_use_gets_its_own(scenes):
    with contextlib.ExitStack() as held:
        for _ in range(simulation._MAX_WORLDS):
            held.enter_context(reused_physics(scenes[0]))
        context = multiprocessing.get_context("fork")
        queue = context.Queue()
        child = context.Process(target=_child_features, args=(scenes[0], queue))
        child.start()
        _, values = queue.get(timeout=60)  # waited forever for a turn the parent held
        child.join(60)
    assert child.exitcode == 0
    assert np.array_equal(values, scene_features(scenes[0]).values)


def test_a_forked_child_builds_its_own_worlds_and_gets_the_same_features(scenes):
    expected = scene_features(scenes[0]).values  # the process has an idle world when it forks
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_child_features, args=(scenes[0], queue))
    child.start()
    inherited, values = queue.get(timeout=60)
    child.join(60)
    assert child.exitcode == 0
    assert inherited == 0
    assert np.array_equal(values, expected)


def test_the_image_window_holds_every_pixel_where_an_object_is_seen(scenes):
    for scene in scenes[:6]:
        camera = scene.scenario.camera
        view, projection, _ = visibility._matrices(camera)
        with Physics(scene) as physics:
            physics.settle(scene.ids)
            _, labels = physics.render(view, projection, camera.width, camera.height)
            clouds = visibility.visible_points(physics, camera)
        assert [len(c) for c in clouds] == [int((labels == k).sum()) for k in range(len(clouds))]


def test_a_world_refuses_interpenetrating_bodies_as_a_new_physics_does_and_serves_on(scenes):
    other = scenes[3]
    expected = scene_features(other).values
    inside = make_scene(
        "logistics", ("a", "dhl_box", [2.8, -0.4, 0.309]), ("b", "barrel", [2.85, -0.4, 0.281])
    )
    with pytest.raises(SceneError, match="interpenetrates"):
        scene_features(inside)
    assert np.array_equal(scene_features(other).values, expected)
