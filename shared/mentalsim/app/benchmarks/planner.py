"""``mentalsim bench planner``: speed, fidelity and robustness of the planner.

Every part runs on a fixed, seeded set of generated 4-object scenes of both scenarios:

- **speed**: ``seconds_per_plan`` (mean wall time of a nominal pruned plan in one process),
  ``pruned_fraction``, ``optimum_unchanged`` (pruned and exhaustive search agree),
  ``speedup_2_processes`` and ``physics_fraction`` (share of time in ``stepSimulation``);
- **oracle**: every order of a scene carried out nominally (:func:`mentalsim.damage.execute`
  without noise): the planner's nominal answer against the cheapest carried-out order, by
  damage (:func:`mentalsim.cost.sequence_damage`); the target is a gap within 5 % + 0.05;
- **noise**: each answer carried out under ``test_draws`` fresh draws of ``Noise()`` per scene
  (common random numbers: the k-th draw is the same for every answer), each run's cost capped at
  ``RUN_CAP``, for the robust answer (:func:`mentalsim.robust.plan_robust`, its default budget),
  the nominal answer, nearest-first, and the *noise oracle*: the order with the lowest mean over
  all orders, chosen on ``selection_draws`` other draws;
- **table2**: Table 2's pruning shares and the share of relaxed plans over noisy repetitions.
"""

from __future__ import annotations

import itertools
import math
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np
from tqdm import tqdm

from mentalsim.damage import BASELINES, execute, execute_many
from mentalsim.errors import SceneError
from mentalsim.generation import generate_scenes
from mentalsim.noise import NOISELESS, Noise, NoiseDraw
from mentalsim.planner import plan, pruned_counts
from mentalsim.robust import DEFAULT_BUDGET, plan_robust
from mentalsim.scenarios import BUILTIN_SCENARIOS

SCENARIOS = tuple(BUILTIN_SCENARIOS)  # the registry's scenarios, in its order
PARTS = ("speed", "oracle", "noise", "table2")
RUN_CAP = 50.0  # a run's cost is capped here in the noise comparison
_THROUGHPUT_ROUNDS = 2  # times every scene is planned in the throughput measurement
_TEST, _SELECTION = 1, 2  # draw streams of the noise comparison
_MAX_DRAW_TRIES = 3  # draws tried for one run before the run counts as unstable


def _scenes(n: int, seed: int, variants: int = 1):
    out = []
    for name in SCENARIOS:
        for s, group in enumerate(generate_scenes(BUILTIN_SCENARIOS[name], n, seed=seed,
                                                  variants=variants)):  # fmt: skip
            out += [(name, s, v, scene) for v, scene in enumerate(group)]
    return out


def _pool(processes: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(processes, mp_context=get_context("fork"))


def _plan_seconds(scene) -> float:
    return plan(scene).seconds


def _throughput(scenes, processes: int) -> float:
    """Plans per second over ``_THROUGHPUT_ROUNDS`` passes through the scenes."""
    work = list(scenes) * _THROUGHPUT_ROUNDS
    with _pool(processes) as pool:
        list(pool.map(_plan_seconds, work[:processes]))  # warm up the workers
        start = time.perf_counter()
        list(pool.map(_plan_seconds, work))
        return len(work) / (time.perf_counter() - start)


def speed(scenes_per_scenario: int = 6, seed: int = 0, progress: bool = False) -> dict:
    scenes = _scenes(scenes_per_scenario, seed)
    per_scene = []
    for name, _, _, scene in tqdm(scenes, desc="speed", unit="scene", disable=not progress):
        pruned = plan(scene)
        full = plan(scene, exhaustive=True)
        same = pruned.sequence == full.sequence and math.isclose(
            pruned.damage, full.damage, rel_tol=1e-9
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
    one = _throughput([s for *_, s in scenes], 1)
    two = _throughput([s for *_, s in scenes], 2)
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


def _nominal_runs(scene) -> list[dict]:
    """Every order of ``scene`` carried out without noise."""
    draw = NoiseDraw(NOISELESS, (0,))
    out = []
    for order in itertools.permutations(scene.ids):
        run = execute(scene, list(order), draw=draw)
        out.append(
            {"order": list(order), "damage": run.damage, "lost": len(run.lost),
             "failures": len(run.failures)}
        )  # fmt: skip
    return out


def _gap(task) -> dict:
    name, index, scene = task
    nominal = plan(scene)
    runs = [r for r in _nominal_runs(scene) if not r["failures"]]
    best = min(runs, key=lambda r: r["damage"])
    allowed = 1.05 * best["damage"] + 0.05
    return {
        "scenario": name,
        "scene": index,
        "planner_sequence": nominal.sequence,
        "planner_damage": nominal.damage if nominal.sequence else None,
        "cheapest_order": best["order"],
        "cheapest_damage": best["damage"],
        "within_target": bool(nominal.sequence) and nominal.damage <= allowed,
        "relaxed": nominal.relaxed,
    }


def oracle(scenes_per_scenario: int = 10, seed: int = 0, processes: int = 2,
           progress: bool = False) -> dict:  # fmt: skip
    tasks = [(name, s, scene) for name, s, _, scene in _scenes(scenes_per_scenario, seed)]
    with _pool(processes) as pool:
        rows = list(
            tqdm(pool.map(_gap, tasks), total=len(tasks), desc="oracle", disable=not progress)
        )
    return {
        "scenes": len(rows),
        "within_target": sum(r["within_target"] for r in rows),
        "worst_gap": max(
            (r["planner_damage"] - r["cheapest_damage"]) / r["cheapest_damage"]
            if r["planner_damage"] is not None
            else math.inf
            for r in rows
        ),  # fmt: skip
        "per_scene": rows,
    }


def _draw(seed, stream, scenario, index, k) -> NoiseDraw:
    rng = np.random.default_rng(np.random.SeedSequence([seed, stream, scenario, index, k]))
    return NoiseDraw.from_rng(rng, Noise())


def _runs(task) -> list[list[dict]]:
    """Every order of a scene carried out under ``n`` draws of a stream: one list per order. A
    draw that does not settle is replaced by the next one, for every order alike."""
    name, index, scene, orders, seed, stream, n = task
    out: list[list[dict]] = [[] for _ in orders]
    k = 0
    while len(out[0]) < n and k < n * _MAX_DRAW_TRIES:
        draw = _draw(seed, stream, SCENARIOS.index(name), index, k)
        k += 1
        try:
            runs = execute_many(scene, orders, draw=draw)
        except SceneError:
            continue
        for mine, run in zip(out, runs, strict=True):
            mine.append({"cost": min(run.cost, RUN_CAP), "lost": len(run.lost),
                         "damage": min(run.damage, RUN_CAP)})  # fmt: skip
    return out


def noise(scenes_per_scenario: int = 20, seed: int = 0, test_draws: int = 5,
          selection_draws: int = 8, budget: float = DEFAULT_BUDGET, processes: int = 2,
          progress: bool = False) -> dict:  # fmt: skip
    """The noise comparison (module docstring); robust plans are timed one at a time."""
    scenes = _scenes(scenes_per_scenario, seed)
    rows = []
    bar = tqdm(total=len(scenes), desc="noise", unit="scene", disable=not progress)
    with bar:
        for name, index, _, scene in scenes:
            robust = plan_robust(scene, seed=(seed, index), time_budget=budget,
                                 processes=processes)  # fmt: skip
            nominal = plan(scene)
            every = [list(o) for o in itertools.permutations(scene.ids)]
            tasks = [
                (name, index, scene, every, seed, stream, n)
                for stream, n in ((_SELECTION, selection_draws), (_TEST, test_draws))
            ]
            with _pool(processes) as pool:
                selection, test = pool.map(_runs, tasks)  # fmt: skip
            orders = {tuple(o): {"order": o, "selection": s, "test": t}
                      for o, s, t in zip(every, selection, test, strict=True)}  # fmt: skip
            chosen = min(
                orders.values(), key=lambda r: np.mean([x["damage"] for x in r["selection"]])
            )
            answers = {
                "robust": robust.sequence,
                "nominal": nominal.sequence,
                "nearest_first": BASELINES["nearest_first"](scene, np.random.default_rng(0)),
                "oracle": chosen["order"],
            }
            row = {"scenario": name, "scene": index, "robust_seconds": robust.seconds}
            for key, order in answers.items():
                test = orders[tuple(order)]["test"] if order else []
                row[key] = {
                    "order": order,
                    "cost": float(np.mean([x["cost"] for x in test])) if test else RUN_CAP,
                    "damage": float(np.mean([x["damage"] for x in test])) if test else RUN_CAP,
                    "lost": float(np.mean([x["lost"] for x in test])) if test else 0.0,
                }
            rows.append(row)
            bar.update()
    out: dict = {"scenes_per_scenario": scenes_per_scenario, "test_draws": test_draws,
                 "selection_draws": selection_draws, "budget": budget}  # fmt: skip
    for name in SCENARIOS:
        mine = [r for r in rows if r["scenario"] == name]
        entry = {}
        for key in ("robust", "nominal", "nearest_first", "oracle"):
            entry[f"{key}_cost"] = float(np.mean([r[key]["cost"] for r in mine]))
            entry[f"{key}_lost"] = float(np.mean([r[key]["lost"] for r in mine]))
        entry["robust_over_nearest_first"] = entry["robust_cost"] / entry["nearest_first_cost"]
        entry["nominal_over_nearest_first"] = entry["nominal_cost"] / entry["nearest_first_cost"]
        entry["robust_over_oracle"] = entry["robust_cost"] / entry["oracle_cost"]
        entry["robust_loses_to_nearest_first"] = sum(
            r["robust"]["cost"] > r["nearest_first"]["cost"] for r in mine
        )
        entry["robust_seconds_median"] = float(np.median([r["robust_seconds"] for r in mine]))
        entry["robust_seconds_max"] = float(np.max([r["robust_seconds"] for r in mine]))
        out[name] = entry
    out["per_scene"] = rows
    return out


def _repetition_task(task) -> dict | None:
    name, index, variant, scene, seed, r = task
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3, index, variant, r]))
    try:
        result = plan(scene, rng=rng, noise=Noise())
    except SceneError:
        return None
    return {"scenario": name, "pruned": result.pruned, "total": result.total_nodes,
            "relaxed": result.relaxed, "feasible": result.sequence is not None,
            "regrasps": result.regrasps, "simulated": result.simulated_nodes}  # fmt: skip


def table2(scenes_per_scenario: int = 80, variants: int = 5, repetitions: int = 2,
           seed: int = 0, processes: int = 2, progress: bool = False) -> dict:  # fmt: skip
    """Table 2's pruning shares and relaxed plans over noisy repetitions of generated scenes."""
    tasks = [(name, s, v, scene, seed, r)
             for name, s, v, scene in _scenes(scenes_per_scenario, seed, variants)
             for r in range(repetitions)]  # fmt: skip
    with _pool(processes) as pool:
        rows = list(tqdm(pool.map(_repetition_task, tasks, chunksize=4), total=len(tasks),
                         desc="table 2", disable=not progress))  # fmt: skip
    out: dict = {"scenes_per_scenario": scenes_per_scenario, "variants": variants,
                 "repetitions": repetitions}  # fmt: skip
    for name in SCENARIOS:
        mine = [r for r in rows if r is not None and r["scenario"] == name]
        total = sum(r["total"] for r in mine)
        pruned = pruned_counts(*(r["pruned"] for r in mine))
        entry = {f"{k}_share": n / total for k, n in pruned.items()}
        entry["plans"] = len(mine)
        entry["unstable_draws"] = sum(
            1 for r, t in zip(rows, tasks, strict=True) if r is None and t[0] == name
        )
        entry["relaxed_share"] = sum(r["relaxed"] for r in mine) / len(mine)
        entry["regrasps_per_simulated_node"] = sum(r["regrasps"] for r in mine) / max(
            1, sum(r["simulated"] for r in mine)
        )
        entry["infeasible_share"] = sum(not r["feasible"] for r in mine) / len(mine)
        out[name] = entry
    return out


def run_benchmark(*, parts=PARTS, scenes_per_scenario: int = 6, seed: int = 0,
                  progress: bool = True, **sizes) -> dict:  # fmt: skip
    """The chosen parts; ``sizes``: ``oracle_scenes``, ``noise_scenes``, ``test_draws``,
    ``table2_scenes``."""
    report: dict = {}
    if "speed" in parts:
        report["speed"] = speed(scenes_per_scenario, seed, progress)
    if "oracle" in parts:
        report["oracle"] = oracle(sizes.get("oracle_scenes", 10), seed, progress=progress)
    if "noise" in parts:
        report["noise"] = noise(
            sizes.get("noise_scenes", 20), seed, sizes.get("test_draws", 5), progress=progress
        )
    if "table2" in parts:
        report["table2"] = table2(sizes.get("table2_scenes", 80), seed=seed, progress=progress)
    return report
