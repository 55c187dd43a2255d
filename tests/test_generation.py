"""Training scene generation (Section 2.2) and scenes with more than four objects (6.1.3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import make_scene
from mentalsim.clustering import clusters, plan_scene
from mentalsim.generation import generate_scenes, write_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import check_in_workspace, load_scene, parse_scene
from mentalsim.simulation import REST_CHECK, Physics


def test_generated_scenes_are_identical_for_the_same_seed():
    a = generate_scenes(BUILTIN_SCENARIOS["supermarket"], 2, seed=5, variants=2)
    b = generate_scenes(BUILTIN_SCENARIOS["supermarket"], 2, seed=5, variants=2)
    assert [[s.to_dict() for s in g] for g in a] == [[s.to_dict() for s in g] for g in b]


def test_generated_scenes_rest_inside_the_workspace_with_the_published_object_set():
    for name in ("logistics", "supermarket"):
        scenario = BUILTIN_SCENARIOS[name]
        for group in generate_scenes(scenario, 2, seed=2, variants=3):
            assert len(group) == 3
            for scene in group:
                assert sorted(o.type.name for o in scene.objects) == sorted(scenario.object_set)
                for o in scene.objects:
                    check_in_workspace(scenario, o)
                with Physics(scene) as physics:  # no interpenetration beyond the tolerance
                    physics.settle(scene.ids, 0.5)
                    moved = [
                        np.linalg.norm(physics.pose(o.id)[:3] - np.asarray(o.position))
                        for o in scene.objects
                    ]
                assert max(moved) < 0.01  # settled scenes stay put


def test_a_generated_scene_started_in_a_new_world_is_at_rest_at_once():
    """Scene 11 of the held-out container seed (``bench strategy``) once came to rest only in
    the world that dropped it: started anew from its poses, its boxes slid for the whole 3 s of
    settling (720 steps of every plan and every API request). Its stored form is at rest now."""
    (group,) = generate_scenes(BUILTIN_SCENARIOS["logistics"], 1, seed=1013, first=11, variants=2)
    for scene in group:
        stored = parse_scene(scene.to_dict())
        with Physics(stored) as physics:
            assert physics.settle(stored.ids) == REST_CHECK  # at rest at the first check


def test_variants_of_a_scene_differ_but_stay_close():
    (group,) = generate_scenes(BUILTIN_SCENARIOS["logistics"], 1, seed=3, variants=3)
    base, variant = group[0], group[1]
    shifts = [
        np.linalg.norm(np.subtract(o.position[:2], variant.object(o.id).position[:2]))
        for o in base.objects
    ]
    assert max(shifts) > 0
    assert np.median(shifts) < 0.05


def test_written_scenes_load_back(tmp_path):
    scenes = generate_scenes(BUILTIN_SCENARIOS["supermarket"], 1, seed=0, variants=2)
    paths = write_scenes(scenes, tmp_path)
    assert [p.name for p in paths] == ["scene_000_v0.json", "scene_000_v1.json"]
    loaded = load_scene(paths[1])
    assert loaded.to_dict() == json.loads(paths[1].read_text())


def _eight_objects():
    return make_scene(
        "logistics",
        ("a1", "dhl_box", [2.5, -0.7, 0.309]),
        ("a2", "dhl_box", [2.5, -0.7, 0.608]),
        ("a3", "barrel", [2.6, -0.3, 0.281]),
        ("a4", "detergent_bottle", [2.3, -0.5, 0.26]),
        ("b1", "dhl_box", [3.5, 0.7, 0.309]),
        ("b2", "dhl_box", [3.5, 0.7, 0.608]),
        ("b3", "barrel", [3.4, 0.3, 0.281]),
        ("b4", "detergent_bottle", [3.2, 0.6, 0.26]),
    )


def test_eight_objects_split_into_two_clusters_of_four_near_ones_first():
    groups = clusters(_eight_objects())
    assert [sorted(g) for g in groups] == [["a1", "a2", "a3", "a4"], ["b1", "b2", "b3", "b4"]]


def test_eight_objects_are_planned_into_one_sequence_that_keeps_stacks_in_order():
    result = plan_scene(_eight_objects())
    assert sorted(result.sequence) == sorted(["a1", "a2", "a3", "a4", "b1", "b2", "b3", "b4"])
    seq = result.sequence
    assert seq.index("a2") < seq.index("a1") and seq.index("b2") < seq.index("b1")
    # the first cluster plans with 4 extra passive objects (64 nodes), the second without (40)
    assert result.total_nodes == 64 + 40
    assert len(result.node_costs) == 7


def test_a_scene_index_whose_stream_gives_no_stable_scene_is_drawn_again_not_fatal(monkeypatch):
    """Scene 248 of seed 0 (logistics, 2 variants) has no stable scene in its stream: a trained
    campaign used to stall on it at every tick. It is drawn from a further stream, and the
    scenes around it are exactly what they were.

    Every draw of ``generate_scenes`` is recorded (its stream's entropy and its scenes or error)
    rather than repeated: the failing stream costs all of its 50 attempts each time."""
    from mentalsim import generation
    from mentalsim.generation import UnstableSceneError, generate_scene

    draws = []

    def recorded(scenario, rng, **kwargs):
        entropy = tuple(rng.bit_generator.seed_seq.entropy)
        try:
            scenes = generate_scene(scenario, rng, **kwargs)
        except UnstableSceneError as error:
            draws.append((entropy, error))
            raise
        draws.append((entropy, scenes))
        return scenes

    scenario = BUILTIN_SCENARIOS["logistics"]
    monkeypatch.setattr(generation, "generate_scene", recorded)
    before, failing, after = generate_scenes(scenario, 3, seed=0, variants=2, first=247)
    monkeypatch.undo()
    assert [entropy for entropy, _ in draws] == [(0, 247), (0, 248), (0, 248, 1), (0, 249)]
    with pytest.raises(UnstableSceneError, match="could not generate a stable logistics scene"):
        raise draws[1][1]  # what the stream of scene 248 itself gave
    assert len(failing) == 2 and failing[0] != before[0] and failing[0] != after[0]
    again = generate_scene(scenario, np.random.default_rng(np.random.SeedSequence([0, 249])),
                           variants=2)  # fmt: skip
    assert after == again  # an index whose stream works is drawn as before, after a redraw too
