"""Training scene generation (Section 2.2).

Objects are spawned in clusters around random centroids drawn from the scenario's spawn region,
each with a random 6-D pose, so that they are likely to touch, support or obstruct each other.
Interpenetrations are removed (the paper uses PROMTS; here each object is raised until it
overlaps nothing already placed), then the scene is dropped and settled until at rest. The
settled poses are then started again in a new world, as every user of the scene starts them
(a world that dropped the objects keeps their contacts' history, a new one does not): where they
still move, they are settled there and taken again, up to :data:`_RESETTLES` times. A scene
that does not come to rest inside the workspace is drawn again.

Variants of a base scene (paper: 5; variant 0 is the base scene itself) perturb the settled
base scene with stochastic pose noise, 1 cm horizontally and 0.25 rad in roll and pitch
(``docs/facts.md#training-scenes``: the published variants spread by 1.4 cm and a median
0.23 rad), and drop and settle it again.
"""

from __future__ import annotations

import contextlib
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from mentalsim.catalogue import BUILTIN_TYPES, ObjectType
from mentalsim.errors import SceneError
from mentalsim.scenarios import Scenario
from mentalsim.scene import Scene, SceneObject, canonical_order, check_in_workspace
from mentalsim.simulation import REST_CHECK, Physics

VARIANT_POSITION_NOISE = 0.01  # metres per horizontal axis
VARIANT_TILT_NOISE = 0.25  # radians of roll and pitch
_CLUSTER_SPREAD = 0.5  # of an object's largest extent: spread of objects around a centroid
_RAISE_STEP = 0.01  # metres an overlapping object is raised at a time
_SETTLE_SECONDS = 4.0
_REST_LINEAR = 0.001  # m/s: a training scene is settled more strictly than a removal
_REST_ANGULAR = 0.01  # rad/s
_MAX_ATTEMPTS = 50
_RESETTLES = 3  # new worlds a scene's poses get to come to rest in at the first rest check
_REDRAWS = 3  # further random streams tried for a scene index whose stream gives no stable scene


class UnstableSceneError(SceneError):
    """No stable scene came out of a random stream (``generate_scene``)."""


@dataclass(frozen=True)
class _Spawn:
    object_id: str
    type: ObjectType
    position: np.ndarray
    orientation: np.ndarray


def _ids(types: list[ObjectType]) -> list[str]:
    counts = Counter(t.name for t in types)
    seen: Counter = Counter()
    ids = []
    for t in types:
        seen[t.name] += 1
        ids.append(t.name if counts[t.name] == 1 else f"{t.name}_{seen[t.name]}")
    return ids


def _draw_spawns(scenario: Scenario, types: list[ObjectType], rng) -> list[_Spawn]:
    lo, hi = np.asarray(scenario.spawn_lo), np.asarray(scenario.spawn_hi)
    n_clusters = int(rng.integers(1, max(1, len(types) // 2) + 1))
    centroids = rng.uniform(lo, hi, size=(n_clusters, 3))
    spawns = []
    for object_id, object_type in zip(_ids(types), types, strict=True):
        centroid = centroids[rng.integers(n_clusters)]
        spread = _CLUSTER_SPREAD * float(object_type.shape.extents.max())
        position = centroid + rng.normal(0.0, spread, 3) * [1, 1, 0]
        position = np.clip(position, lo, hi)
        orientation = Rotation.random(random_state=rng).as_quat()
        spawns.append(_Spawn(object_id, object_type, position, orientation))
    return spawns


def _vary(spawns: list[_Spawn], rng) -> list[_Spawn]:
    varied = []
    for s in spawns:
        position = s.position + rng.normal(0.0, VARIANT_POSITION_NOISE, 3) * [1, 1, 0]
        tilt = Rotation.from_euler("xy", rng.normal(0.0, VARIANT_TILT_NOISE, 2))
        orientation = (tilt * Rotation.from_quat(s.orientation)).as_quat()
        varied.append(_Spawn(s.object_id, s.type, position, orientation))
    return varied


def _drop(scenario: Scenario, spawns: list[_Spawn]) -> Scene | None:
    """Place without overlap, drop and settle; ``None`` if the result is not a valid scene."""
    objects = [
        SceneObject(s.object_id, s.type, tuple(s.position), tuple(s.orientation)) for s in spawns
    ]
    with Physics(Scene(scenario, tuple(objects)), validate=False) as physics:
        for s in spawns:
            physics.park(s.object_id)
        for s in spawns:
            extents = Rotation.from_quat(s.orientation).apply(s.type.shape.model_points())
            position = s.position.copy()
            position[2] = scenario.floor_z - extents[:, 2].min() + 0.002
            physics.place(s.object_id, position, s.orientation)
            while physics.penetration(s.object_id) > 0.0:
                position[2] += _RAISE_STEP
                if position[2] > scenario.workspace_hi[2]:
                    return None
                physics.place(s.object_id, position, s.orientation)
        ids = [s.object_id for s in spawns]
        physics.settle(ids, _SETTLE_SECONDS, linear=_REST_LINEAR, angular=_REST_ANGULAR)
        if not physics.at_rest(ids, _REST_LINEAR, _REST_ANGULAR):
            return None
        settled = _posed(physics, objects)
    return _at_rest_anew(Scene(scenario, tuple(canonical_order(settled))))


def _posed(physics: Physics, objects) -> list[SceneObject]:
    """The objects at their poses in ``physics``."""
    return [o.with_pose(*np.split(physics.pose(o.id), [3])) for o in objects]


def _at_rest_anew(scene: Scene) -> Scene | None:
    """``scene`` with poses at rest at the first rest check of a new world (what the planner and
    the features start from), settled again in new worlds as needed; ``None`` if they never
    come to rest so, or leave the workspace."""
    for _ in range(_RESETTLES + 1):
        try:
            for o in scene.objects:
                check_in_workspace(scene.scenario, o)
        except SceneError:
            return None
        with Physics(scene, validate=False) as physics:
            if physics.settle(scene.ids) <= REST_CHECK:
                return scene
            scene = scene.with_objects(_posed(physics, scene.objects))
    return None


def generate_scene(
    scenario: Scenario,
    rng: np.random.Generator,
    *,
    types: list[str] | None = None,
    variants: int = 5,
) -> list[Scene]:
    """One base scene and its noisy variants, ``variants`` scenes in all (variant 0 is the base).

    Parameters
    ----------
    scenario : Scenario
    rng : numpy.random.Generator
        All randomness of this scene.
    types : list of str, optional
        Object types to spawn; the scenario's published object set by default.
    variants : int
        Number of variants (paper: 5).
    """
    names = list(types or scenario.object_set)
    unknown = [n for n in names if n not in BUILTIN_TYPES]
    if unknown or not names:
        raise SceneError(f"cannot generate scenes of unknown object types {unknown or names}")
    object_types = [BUILTIN_TYPES[n] for n in names]
    for _ in range(_MAX_ATTEMPTS):
        spawns = _draw_spawns(scenario, object_types, rng)
        base = _drop(scenario, spawns)
        if base is None:
            continue
        scenes = [base]
        settled = [
            _Spawn(o.id, o.type, np.asarray(o.position), np.asarray(o.orientation))
            for o in sorted(base.objects, key=lambda o: o.position[2])  # lowest placed first
        ]
        for _ in range(variants * _MAX_ATTEMPTS):
            if len(scenes) == variants:
                return scenes
            variant = _drop(scenario, _vary(settled, rng))
            if variant is not None:
                scenes.append(variant)
    raise UnstableSceneError(f"could not generate a stable {scenario.name} scene of {names}")


def generate_scenes(
    scenario: Scenario,
    n_scenes: int,
    *,
    seed: int,
    variants: int = 5,
    types: list[str] | None = None,
    first: int = 0,
    progress: bool = False,
) -> list[list[Scene]]:
    """Scenes ``first``.. ``first + n_scenes - 1`` with their variants; scene s is drawn from
    ``SeedSequence([seed, s])``, so a campaign can grow without repeating a scene. A stream
    that gives no stable scene (rare: one scene in a few hundred) is drawn again from
    ``SeedSequence([seed, s, k])``, k = 1, 2, ...: a campaign never stalls on one index."""

    def draw(s: int, k: int) -> list[Scene]:
        entropy = [seed, s] if k == 0 else [seed, s, k]
        rng = np.random.default_rng(np.random.SeedSequence(entropy))
        return generate_scene(scenario, rng, types=types, variants=variants)

    def one(s: int) -> list[Scene]:
        for k in range(_REDRAWS):
            with contextlib.suppress(UnstableSceneError):
                return draw(s, k)
        return draw(s, _REDRAWS)  # the last stream's error, if it fails too, is raised

    return [
        one(s)
        for s in tqdm(
            range(first, first + n_scenes), desc="generating", unit="scene", disable=not progress
        )
    ]


def write_scenes(scenes: list[list[Scene]], out: Path) -> list[Path]:
    """Write ``scene_SSS_vV.json`` files into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for s, group in enumerate(scenes):
        for v, scene in enumerate(group):
            path = out / f"scene_{s:03d}_v{v}.json"
            path.write_text(json.dumps(scene.to_dict(), indent=2) + "\n")
            paths.append(path)
    return paths
