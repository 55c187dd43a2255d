"""``mentalsim bench planner``: speed, pruning and parallel throughput of the planner.

On a fixed set of generated 4-object scenes of both scenarios (seeded), one repetition per plan:

- ``seconds_per_plan``: mean wall time of a pruned plan in one process;
- ``pruned_fraction``: mean share of tree nodes pruned (Section 6.1.4, Table 2);
- ``optimum_unchanged``: share of scenes where the pruned and the exhaustive search agree on
  the optimum (sequence and cost);
- ``speedup_2_processes``: plans per second with 2 forked processes over 1;
- ``physics_fraction``: share of planning wall time spent in ``stepSimulation``.

All plans are nominal (no injected noise) so that pruned and exhaustive searches see the same
physics.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from tqdm import tqdm

from mentalsim.generation import generate_scenes
from mentalsim.planner import plan
from mentalsim.scenarios import BUILTIN_SCENARIOS

_THROUGHPUT_ROUNDS = 2  # times every scene is planned in the throughput measurement


def _plan_seconds(scene) -> float:
    return plan(scene).seconds


def _throughput(scenes, processes: int) -> float:
    """Plans per second over ``_THROUGHPUT_ROUNDS`` passes through the scenes."""
    work = list(scenes) * _THROUGHPUT_ROUNDS
    with ProcessPoolExecutor(processes, mp_context=get_context("fork")) as pool:
        list(pool.map(_plan_seconds, work[:processes]))  # warm up the workers
        start = time.perf_counter()
        list(pool.map(_plan_seconds, work))
        return len(work) / (time.perf_counter() - start)


def run_benchmark(*, scenes_per_scenario: int = 6, seed: int = 0, progress: bool = True) -> dict:
    scenes = []
    for name in ("logistics", "supermarket"):
        groups = generate_scenes(
            BUILTIN_SCENARIOS[name], scenes_per_scenario, seed=seed, variants=1
        )
        scenes += [(name, group[0]) for group in groups]
    per_scene = []
    for name, scene in tqdm(scenes, desc="planning", unit="scene", disable=not progress):
        pruned = plan(scene)
        full = plan(scene, exhaustive=True)
        same = pruned.sequence == full.sequence and (
            pruned.cost == full.cost or math.isclose(pruned.cost, full.cost, rel_tol=1e-9)
        )
        per_scene.append(
            {
                "scenario": name,
                "sequence": pruned.sequence,
                "cost": pruned.cost if math.isfinite(pruned.cost) else None,
                "seconds": pruned.seconds,
                "exhaustive_seconds": full.seconds,
                "physics_seconds": pruned.physics_seconds,
                "pruned_fraction": pruned.pruned_fraction,
                "pruned": pruned.pruned,
                "simulated_nodes": pruned.simulated_nodes,
                "optimum_unchanged": same,
            }
        )
    n = len(per_scene)
    one = _throughput([s for _, s in scenes], 1)
    two = _throughput([s for _, s in scenes], 2)
    return {
        "scenes": n,
        "seconds_per_plan": sum(r["seconds"] for r in per_scene) / n,
        "exhaustive_seconds_per_plan": sum(r["exhaustive_seconds"] for r in per_scene) / n,
        "pruned_fraction": sum(r["pruned_fraction"] for r in per_scene) / n,
        "optimum_unchanged": sum(r["optimum_unchanged"] for r in per_scene) / n,
        "speedup_2_processes": two / one,
        "plans_per_second_1_process": one,
        "plans_per_second_2_processes": two,
        "physics_fraction": sum(r["physics_seconds"] for r in per_scene)
        / sum(r["seconds"] for r in per_scene),
        "per_scene": per_scene,
    }
