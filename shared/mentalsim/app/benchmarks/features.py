"""``mentalsim bench features``: how long the features of one scene take (budget 50 ms wall,
target 7 ms of CPU).

On generated 4-object scenes of both scenarios (seeded, one variant each), every scene's
:func:`mentalsim.features.scene_features` (in one encoding) is timed ``repeats`` times as the
API's model path runs it: in one warm worker thread (the first request of each scenario, which
builds that scenario's world, is reported apart) with the shipped visibility calibration
already loaded, visibility included (pybullet runs on one core). Reported in milliseconds of
wall time and of CPU time (``time.process_time``): median, mean, 95th percentile and maximum
over all timings, the CPU median per scenario, the CPU time of each scenario's first request,
and the CPU medians of the parts: getting the scene's world, settling it, the visibility image
(render, back-projection, hulls) and everything else.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack

import numpy as np

from mentalsim.features import DEFAULT_ENCODING, check_encoding, scene_features
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.simulation import reused_physics
from mentalsim.visibility import load_calibration, visibility_ratios

BUDGET_MS = 50.0  # issue 4's budget for one 4-object scene, wall time
TARGET_CPU_MS = 7.0  # issue 16's target, CPU time on a warm worker thread


def _request(scene, encoding: str, calibration) -> tuple[float, float]:
    """Wall and CPU milliseconds of one scene's features."""
    wall, cpu = time.perf_counter(), time.process_time()
    scene_features(scene, encoding=encoding, visibility=calibration)
    return 1000 * (time.perf_counter() - wall), 1000 * (time.process_time() - cpu)


def _cpu_ms(function) -> tuple[float, object]:
    start = time.process_time()
    result = function()
    return 1000 * (time.process_time() - start), result


def _parts(scene) -> dict[str, float]:
    """CPU milliseconds of the parts of one scene's features, on the scenario's warm world."""
    with ExitStack() as stack:
        load, physics = _cpu_ms(lambda: stack.enter_context(reused_physics(scene)))
        settle, _ = _cpu_ms(lambda: physics.settle(scene.ids))
        visibility, _ = _cpu_ms(lambda: visibility_ratios(physics, scene.scenario.camera))
    return {"load_cpu_ms": load, "settle_cpu_ms": settle, "visibility_cpu_ms": visibility}


def _stats(prefix: str, values: np.ndarray) -> dict[str, float]:
    return {
        f"{prefix}median": float(np.median(values)),
        f"{prefix}mean": float(values.mean()),
        f"{prefix}p95": float(np.percentile(values, 95)),
        f"{prefix}max": float(values.max()),
    }


def run_benchmark(
    *,
    scenes_per_scenario: int = 5,
    seed: int = 0,
    repeats: int = 5,
    encoding: str = DEFAULT_ENCODING,
) -> dict:
    check_encoding(encoding)
    scenes = []
    for name in BUILTIN_SCENARIOS:
        scenario = BUILTIN_SCENARIOS[name]
        groups = generate_scenes(scenario, scenes_per_scenario, seed=seed, variants=1)
        scenes += [(name, group[0]) for group in groups]
    calibrations = {}
    for name in BUILTIN_SCENARIOS:
        types = [o.type for n, scene in scenes if n == name for o in scene.objects]
        calibrations[name] = load_calibration(BUILTIN_SCENARIOS[name], types)
    with ThreadPoolExecutor(1, thread_name_prefix="mentalsim-features") as worker:

        def run(function, *args):
            return worker.submit(function, *args).result()

        first = {}
        for name, scene in scenes:  # the first request of each scenario builds its world
            if name not in first:
                first[name] = run(_request, scene, encoding, calibrations[name])[1]
        per_scene, timings = [], []
        for name, scene in scenes:
            times = [run(_request, scene, encoding, calibrations[name]) for _ in range(repeats)]
            timings += times
            cpu = [t[1] for t in times]
            per_scene.append(
                {"scenario": name, "cpu_ms_median": float(np.median(cpu)), **run(_parts, scene)}
            )
    wall, cpu = np.array(timings).T
    names = np.repeat([name for name, _ in scenes], repeats)
    medians = {
        key: float(np.median([s[key] for s in per_scene]))
        for key in ("load_cpu_ms", "settle_cpu_ms", "visibility_cpu_ms")
    }
    return {
        "encoding": encoding,
        "scenes": len(scenes),
        "objects_per_scene": 4,
        "repeats": repeats,
        **_stats("ms_", wall),
        **_stats("cpu_ms_", cpu),
        "cpu_ms_median_by_scenario": {
            str(name): float(np.median(cpu[names == name])) for name in dict.fromkeys(names)
        },
        "first_request_cpu_ms": first,
        "budget_ms": BUDGET_MS,
        "within_budget": bool(np.percentile(wall, 95) <= BUDGET_MS),
        "target_cpu_ms": TARGET_CPU_MS,
        "within_target": bool(np.median(cpu) <= TARGET_CPU_MS),
        **{f"{key}_median": value for key, value in medians.items()},
        "other_cpu_ms_median": float(np.median(cpu)) - sum(medians.values()),
        "per_scene": per_scene,
    }
