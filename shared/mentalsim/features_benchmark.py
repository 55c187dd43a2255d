"""``mentalsim bench features``: how long the features of one scene take (budget 50 ms).

On generated 4-object scenes of both scenarios (seeded, one variant each), every scene's
:func:`mentalsim.features.scene_features` (in one encoding) is timed ``repeats`` times in this
one process with the shipped visibility calibration already loaded, visibility included
(pybullet runs on one core). Reported in milliseconds: median, mean, 95th percentile and
maximum over all timings, and the median of the parts: building the physics, settling it, the
visibility image (render, back-projection, hulls) and everything else.
"""

from __future__ import annotations

import time

import numpy as np

from mentalsim.features import DEFAULT_ENCODING, check_encoding, scene_features
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.simulation import Physics
from mentalsim.visibility import load_calibration, visibility_ratios

BUDGET_MS = 50.0  # the budget for one 4-object scene


def _milliseconds(function) -> tuple[float, object]:
    start = time.perf_counter()
    result = function()
    return 1000 * (time.perf_counter() - start), result


def _parts(scene) -> dict[str, float]:
    build, physics = _milliseconds(lambda: Physics(scene))
    with physics:
        settle, _ = _milliseconds(lambda: physics.settle(scene.ids))
        visibility, _ = _milliseconds(lambda: visibility_ratios(physics, scene.scenario.camera))
    return {"build_ms": build, "settle_ms": settle, "visibility_ms": visibility}


def run_benchmark(
    *,
    scenes_per_scenario: int = 5,
    seed: int = 0,
    repeats: int = 5,
    encoding: str = DEFAULT_ENCODING,
) -> dict:
    check_encoding(encoding)
    scenes = []
    for name in ("logistics", "supermarket"):
        scenario = BUILTIN_SCENARIOS[name]
        groups = generate_scenes(scenario, scenes_per_scenario, seed=seed, variants=1)
        scenes += [(name, group[0]) for group in groups]
    calibrations = {}
    for name in ("logistics", "supermarket"):
        types = [o.type for n, scene in scenes if n == name for o in scene.objects]
        calibrations[name] = load_calibration(BUILTIN_SCENARIOS[name], types)
    first, scene = scenes[0]
    scene_features(scene, encoding=encoding, visibility=calibrations[first])  # warm the caches
    per_scene, timings = [], []
    for name, scene in scenes:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            scene_features(scene, encoding=encoding, visibility=calibrations[name])
            times.append(1000 * (time.perf_counter() - start))
        timings += times
        parts = _parts(scene)
        per_scene.append({"scenario": name, "ms_median": float(np.median(times)), **parts})
    total = np.array(timings)
    medians = {
        key: float(np.median([s[key] for s in per_scene]))
        for key in ("build_ms", "settle_ms", "visibility_ms")
    }
    rest = float(np.median(total)) - sum(medians.values())
    return {
        "encoding": encoding,
        "scenes": len(scenes),
        "objects_per_scene": 4,
        "repeats": repeats,
        "ms_median": float(np.median(total)),
        "ms_mean": float(total.mean()),
        "ms_p95": float(np.percentile(total, 95)),
        "ms_max": float(total.max()),
        "budget_ms": BUDGET_MS,
        "within_budget": bool(np.percentile(total, 95) <= BUDGET_MS),
        **{f"{key}_median": value for key, value in medians.items()},
        "other_ms_median": rest,
        "per_scene": per_scene,
    }
