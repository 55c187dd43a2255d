"""``mentalsim bench strategy``: the damage of the learned strategy, the planner and simple orders.

Per built-in scenario, a fixed set of held-out generated 4-object scenes (``SEED``, a seed no
campaign, reproduction or other benchmark trains on) is cleared by six strategies:

- ``model``: the champion's prediction alone (``mode=model``, Section 4);
- ``auto``: the prediction verified by one nominal simulation and planned where it fails
  (``mode=auto``, Section 5's anytime deployment, :func:`mentalsim.sequencing.decide`);
- ``planner``: the robust plan (:func:`mentalsim.robust.plan_robust`, Section 6.2.3);
- ``random``, ``highest_first``, ``nearest_first``: :data:`mentalsim.damage.BASELINES`.

Each strategy's order is carried out (:func:`mentalsim.damage.execute_many`) under ``draws``
draws of ``Noise()`` per scene, the k-th draw the same for every strategy (common random
numbers); a draw whose world does not settle is replaced by the next one, for every strategy
alike. ``random`` draws a fresh order for each draw; a planner that finds no order scores
``RUN_CAP`` with nothing lost. Per scenario the report gives each
strategy's mean cost (Section 3.1, each run capped at ``RUN_CAP``), lost objects and objects it
could not remove per run, means over the scenes of the per-scene means, and the ratios of
``model`` to ``planner`` and to ``nearest_first`` and of ``auto`` to ``planner``.

The champions are JSON models (:meth:`mentalsim.ranking.PairwiseRanker.load`) of each scenario's
object set, the shipped champions by default (``mentalsim.factory.shipped.DIRECTORY/<object set
key>.json``). Scenes are processed two at a time
in forked processes; the robust plans (the planner's, and ``auto``'s where it falls back) run
in one thread of their scene's process within their time budget, so their answers also depend
on how many runs the budget allowed.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mentalsim.damage import BASELINES, execute_many
from mentalsim.errors import MentalsimError, SceneError
from mentalsim.factory import shipped
from mentalsim.generation import generate_scenes
from mentalsim.noise import Noise, NoiseDraw
from mentalsim.ranking import PairwiseRanker
from mentalsim.robust import DEFAULT_BUDGET, plan_robust
from mentalsim.scenarios import BUILTIN_SCENARIOS
from mentalsim.scene import object_set_key
from mentalsim.sequencing import decide

SCENARIOS = tuple(BUILTIN_SCENARIOS)  # the registry's scenarios, in its order
STRATEGIES = ("model", "auto", "planner", *BASELINES)
SEED = 1013  # held-out scenes: campaigns and reproductions generate from small seeds (0..7)
RUN_CAP = 50.0  # a run's cost is capped here
_DRAW_STREAM, _ORDER_STREAM = 1, 2
_MAX_DRAW_TRIES = 3  # draws tried per run before the scene is left with fewer runs
_PROCESSES = 2


def champion_paths(models: list[str], scenarios=SCENARIOS) -> dict[str, Path]:
    """The model file of each scenario from ``--model`` values: ``SCENARIO=FILE`` or a
    directory of ``<object set key>.json`` files (default: the shipped champions).

    Raises
    ------
    MentalsimError
        Naming the value that is neither, or the first model file that is missing.
    """
    files: dict[str, Path] = {}
    directory = shipped.DIRECTORY
    for value in models:
        name, _, path = value.partition("=")
        if path and name in BUILTIN_SCENARIOS:
            files[name] = Path(path)
        elif Path(value).is_dir():
            directory = Path(value)
        else:
            raise MentalsimError(
                f"--model {value}: not a directory, nor SCENARIO=FILE with SCENARIO one of "
                f"{', '.join(SCENARIOS)}"
            )
    out = {}
    for name in scenarios:
        if name not in BUILTIN_SCENARIOS:
            raise MentalsimError(f"unknown scenario {name!r}: choose from {', '.join(SCENARIOS)}")
        key = object_set_key(BUILTIN_SCENARIOS[name].object_set)
        path = files.get(name, directory / f"{key}.json")
        if not path.is_file():
            raise MentalsimError(
                f"no champion model for {name} (object set {key}): {path} is missing"
            )
        out[name] = path
    return out


def _draw(seed: int, scenario: int, index: int, k: int) -> NoiseDraw:
    rng = np.random.default_rng(np.random.SeedSequence([seed, _DRAW_STREAM, scenario, index, k]))
    return NoiseDraw.from_rng(rng, Noise())


def _scene_task(task) -> dict:
    """One scene: every strategy's order, carried out under the scene's draws."""
    name, index, scene, model, seed, draws, budget = task
    number = SCENARIOS.index(name)
    plan_seed = int(np.random.SeedSequence([seed, number, index]).generate_state(1)[0])
    key = object_set_key(o.type.name for o in scene.objects)
    champions = {key: (0, model)}.get
    orders: dict[str, list[str]] = {}
    row: dict = {"scenario": name, "scene": index}
    start = time.perf_counter()
    orders["model"] = decide(scene, mode="model", champions=champions).sequence
    row["model_seconds"] = time.perf_counter() - start
    with ThreadPoolExecutor(1) as one:  # the robust plans' only worker: this process
        auto = decide(scene, mode="auto", champions=champions, time_budget=budget,
                      seed=plan_seed, executor=one)  # fmt: skip
        planner = plan_robust(scene, seed=plan_seed, time_budget=budget, executor=one)
    orders["auto"], orders["planner"] = auto.sequence, planner.sequence
    row.update(auto_seconds=auto.seconds, auto_verified=auto.verified, auto_method=auto.method,
               planner_seconds=planner.seconds)  # fmt: skip
    runs: dict[str, list[tuple[float, int, int]]] = {s: [] for s in STRATEGIES}
    tried: dict[str, list[list[str]]] = {s: [] for s in STRATEGIES}
    for k in range(draws * _MAX_DRAW_TRIES):
        if len(runs["model"]) == draws:
            break
        rng = np.random.default_rng(np.random.SeedSequence([seed, _ORDER_STREAM, number, index, k]))
        these = {**orders, **{b: choose(scene, rng) for b, choose in BASELINES.items()}}
        distinct = list({tuple(o): list(o) for o in these.values() if o}.values())
        try:
            done = execute_many(scene, distinct, draw=_draw(seed, number, index, k))
        except SceneError:  # this draw's world does not settle: the next one, for all
            continue
        outcome = dict(zip(map(tuple, distinct), done, strict=True))
        for strategy, order in these.items():
            run = outcome.get(tuple(order or ()))  # no order (no feasible plan): at the cap
            tried[strategy].append(order)
            runs[strategy].append(
                (min(run.cost, RUN_CAP), len(run.lost), len(run.failures))
                if run
                else (RUN_CAP, 0, 0)
            )
    for strategy in STRATEGIES:
        mine = np.array(runs[strategy], dtype=float).reshape(-1, 3)
        row[strategy] = {
            "orders": tried[strategy] if strategy == "random" else tried[strategy][:1],
            "runs": len(mine),
            "cost": float(mine[:, 0].mean()) if len(mine) else None,
            "lost": float(mine[:, 1].mean()) if len(mine) else None,
            "failures": float(mine[:, 2].mean()) if len(mine) else None,
        }
    return row


def _summary(rows: list[dict]) -> dict:
    measured = [r for r in rows if r["model"]["runs"]]
    out: dict = {"scenes": len(rows), "scenes_with_runs": len(measured)}
    for strategy in STRATEGIES:
        out[strategy] = {
            figure: float(np.mean([r[strategy][figure] for r in measured]))
            for figure in ("cost", "lost", "failures")
        }
    cost = {s: out[s]["cost"] for s in STRATEGIES}
    out["model_over_planner"] = cost["model"] / cost["planner"]
    out["model_over_nearest_first"] = cost["model"] / cost["nearest_first"]
    out["auto_over_planner"] = cost["auto"] / cost["planner"]
    out["auto_verified_kept"] = sum(r["auto_verified"] is True for r in rows)
    out["auto_planned"] = sum(r["auto_method"] != "model" for r in rows)
    for what in ("model", "auto", "planner"):
        seconds = [r[f"{what}_seconds"] for r in rows]
        out[f"{what}_seconds_median"] = float(np.median(seconds))
        out[f"{what}_seconds_max"] = float(np.max(seconds))
    return out


def run_benchmark(*, models: dict[str, Path], scenes_per_scenario: int = 40, draws: int = 5,
                  seed: int = SEED, budget: float = DEFAULT_BUDGET,
                  progress: bool = False) -> dict:  # fmt: skip
    """The strategy comparison (module docstring) of the scenarios in ``models`` (scenario ->
    model file, :func:`champion_paths`)."""
    loaded = {name: PairwiseRanker.load(path) for name, path in models.items()}
    for name, model in loaded.items():
        labels, objects = len(model.label_names_), len(BUILTIN_SCENARIOS[name].object_set)
        if labels != objects:
            raise MentalsimError(
                f"{models[name]}: a model of {labels} labels, {name} scenes have {objects} objects"
            )
    tasks = [
        (name, index, group[0], loaded[name], seed, draws, budget)
        for name in models
        for index, group in enumerate(
            generate_scenes(BUILTIN_SCENARIOS[name], scenes_per_scenario, seed=seed, variants=1)
        )
    ]
    with ProcessPoolExecutor(_PROCESSES, mp_context=get_context("fork")) as pool:
        rows = list(tqdm(pool.map(_scene_task, tasks), total=len(tasks), desc="strategy",
                         unit="scene", disable=not progress))  # fmt: skip
    report: dict = {"seed": seed, "scenes_per_scenario": scenes_per_scenario, "draws": draws,
                    "budget": budget, "run_cap": RUN_CAP}  # fmt: skip
    for name in models:
        report[name] = {"model_file": str(models[name]),
                        **_summary([r for r in rows if r["scenario"] == name])}  # fmt: skip
    report["per_scene"] = rows
    return report
