"""``mentalsim reproduce``: the paper's experiments (Section 6.2) run through the data factory.

One trained campaign per scenario (Algorithm 4, :mod:`mentalsim.factory.campaigns`) plans ``scenes``
base scenes of ``variants`` variants, ``repetitions`` times each, in batches of ``batch``
scenes after ``initial`` ones; after every batch the trainer's own
:func:`~mentalsim.factory.campaigns.tick` retrains, evaluates and gates the model. When a factory
with live workers runs on the configured ``DATABASE_URL``, the campaigns go to it and its workers
and trainer do the work; otherwise a fresh SQLite database under the output directory is used and a
local pool of forked processes (one per core) runs :func:`mentalsim.factory.jobs.execute_job`
exactly as a worker does, while this process ticks the loop as the trainer service does. Everything
below is then read back from the database:

- **Table 2** (Section 6.2.3): :func:`mentalsim.factory.simulation_statistics.campaign_table2`;
- **Figs. 11-12** (Sections 6.2.3-6.2.5): for two base scenes per scenario,
  :func:`mentalsim.factory.preference_patterns.campaign_patterns`: the first-ranked sequences over
  all their samples, tau and tau_w of each against the most frequent one, the preference weights
  w_ij (Eq. 4.5) and the scene's outlines;
- **Fig. 13** (Section 6.2.6): tau_w on the test scenes of random 2:1 splits of the first N
  scenes, for soft/binary voting with/without preference weights and two sample counts;
- **Fig. 14** (Section 6.2.7): the gate's evaluations
(:func:`mentalsim.factory.campaigns.learning_curve`);
- **damage**: the mean sequence cost of orders carried out with fresh noise
  (:func:`mentalsim.damage.execute`) on the test scenes: the learned strategy (the final
  champion's prediction from the features), the planner's first-ranked sequence and the
  baselines of :data:`mentalsim.damage.BASELINES`.

The result is a JSON-serialisable dict (``results.json``); :mod:`mentalsim.app.report` draws it.
All randomness comes from ``numpy.random.SeedSequence`` streams of ``seed``.
"""

from __future__ import annotations

import os
import signal
import time
from collections import Counter
from dataclasses import asdict, dataclass, replace
from datetime import timedelta
from functools import partial
from itertools import combinations
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select
from tqdm import tqdm

from mentalsim.errors import MentalsimError
from mentalsim.factory.settings import redacted
from mentalsim.repetitions import default_processes
from mentalsim.scenarios import BUILTIN_SCENARIOS

SCENARIOS = tuple(BUILTIN_SCENARIOS)  # the registry's scenarios, in its order
STRATEGIES = ("learned", "planner", "random", "highest_first", "nearest_first")
#: The paper's sizes (Sections 6.2.3, 6.2.6-6.2.7) and the reduced ones of ``--quick``.
FULL = {"scenes": 80, "variants": 5, "repetitions": 100, "splits": 100, "executions": 5}
QUICK = {"scenes": 30, "variants": 3, "repetitions": 20, "splits": 20, "executions": 3}
_FIG13_STREAM = 1313  # random streams of the experiments, apart from scene generation's
_DAMAGE_STREAM = 4242
_CALIBRATION_STREAM = 777
_CALIBRATION_SCENES = 8  # scenes per scenario planned once before the run: the estimate's basis
_POLL = 0.25  # seconds between looks at the jobs table
_LIVE_WORKER = 60.0  # seconds: a worker whose heartbeat is younger is alive
_APART = 0.05  # metres: pairs closer than this along an axis say nothing about it
_LINE_EVERY = 30.0  # seconds between progress lines when stderr is not a terminal


_SAY = partial(print, flush=True)


class ReproductionError(MentalsimError):
    """The experiments cannot be run as asked."""


@dataclass(frozen=True)
class Config:
    """What ``mentalsim reproduce`` runs; defaults are the paper's sizes."""

    scenarios: tuple[str, ...] = SCENARIOS
    scenes: int = FULL["scenes"]
    variants: int = FULL["variants"]
    repetitions: int = FULL["repetitions"]
    splits: int = FULL["splits"]  # Fig. 13: random 2:1 splits per box
    executions: int = FULL["executions"]  # damage: fresh-noise runs per test scene and strategy
    batch: int = 1  # Algorithm 4 / Section 6.2.7: one more scene per retrain
    seed: int = 0
    processes: int = 0  # 0: one per core
    quick: bool = False

    @property
    def initial(self) -> int:
        """Scenes before the first retrain: 10 as in Section 6.2.7, fewer for tiny runs."""
        return min(10, max(3, self.scenes // 2))

    @property
    def workers(self) -> int:
        return self.processes or default_processes()

    def check(self) -> None:
        unknown = [s for s in self.scenarios if s not in BUILTIN_SCENARIOS]
        if unknown or not self.scenarios:
            raise ReproductionError(
                f"unknown scenario {unknown[0] if unknown else ''!r}: "
                f"choose from {', '.join(BUILTIN_SCENARIOS)}"
            )
        if self.scenes < 3:
            raise ReproductionError(
                f"--scenes must be at least 3 (two training scenes and a test scene), "
                f"got {self.scenes}"
            )
        for name in ("variants", "repetitions", "splits", "executions", "batch"):
            if getattr(self, name) < 1:
                raise ReproductionError(f"--{name} must be positive, got {getattr(self, name)}")

    def campaign_name(self, scenario: str) -> str:
        return (
            f"reproduce-{scenario}-s{self.seed}-{self.scenes}x{self.variants}x{self.repetitions}"
            f"-b{self.batch}"
        )

    def sizes(self) -> list[int]:
        """Fig. 13's numbers of scenes: 10, 20, ... up to ``scenes`` (and ``scenes`` itself)."""
        sizes = [n for n in range(10, self.scenes + 1, 10)]
        if not sizes or sizes[-1] != self.scenes:
            sizes.append(self.scenes)
        return sizes

    def sample_levels(self) -> list[int]:
        """Fig. 13's samples per variant used for training: all, and a fifth of them."""
        return sorted({self.repetitions, max(1, self.repetitions // 5)})


# --- the local worker processes -------------------------------------------------------------

_CHILD: dict[str, Any] = {}


def _init_child(url: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _CHILD.clear()
    _CHILD["url"] = url


def _child_sessions():
    if "sessions" not in _CHILD:  # created after the fork, never inherited
        from mentalsim.factory.storage import make_engine, make_sessions

        _CHILD["sessions"] = make_sessions(make_engine(_CHILD["url"]))
    return _CHILD["sessions"]


def _execute(job_id: int) -> str:
    from mentalsim.factory.jobs import execute_job
    from mentalsim.factory.settings import load_settings

    settings = load_settings()
    return execute_job(
        _child_sessions(),
        job_id,
        worker=f"reproduce-{os.getpid()}",
        max_attempts=settings.max_attempts,
        heartbeat=settings.heartbeat,
        stale_after=settings.stale_after,
    )


def _calibrate(task: tuple[str, int, int]) -> float:
    """Seconds of one noisy plan of one generated scene of ``scenario`` (planning only)."""
    from mentalsim.generation import generate_scene
    from mentalsim.repetitions import plan_repetitions
    from mentalsim.scenarios import load_scenario

    scenario, seed, number = task
    rng = np.random.default_rng(np.random.SeedSequence([seed, _CALIBRATION_STREAM, number]))
    scene = generate_scene(load_scenario(scenario), rng, variants=1)[0]
    start = time.perf_counter()
    plan_repetitions(scene, 1, seed=(seed, _CALIBRATION_STREAM, number), processes=1)
    return time.perf_counter() - start


def calibrate(pool, seed: int, scenes: int = _CALIBRATION_SCENES) -> dict[str, float]:
    """Measured seconds per plan of each built-in scenario (mean over ``scenes`` scenes)."""
    tasks = [(s, seed, k) for s in SCENARIOS for k in range(scenes)]
    times = pool.map(_calibrate, tasks)
    return {
        s: float(np.mean(times[k * scenes : (k + 1) * scenes])) for k, s in enumerate(SCENARIOS)
    }


# --- running the campaigns -----------------------------------------------------------------


def live_factory(url: str) -> bool:
    """Whether workers of a running factory have reported to the database at ``url`` lately."""
    from mentalsim.factory.storage import Worker, WorkerStatus, db_utcnow, make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            since = connection.scalar(select(db_utcnow())) - timedelta(seconds=_LIVE_WORKER)
            alive = connection.scalar(
                select(func.count())
                .select_from(Worker)
                .where(Worker.heartbeat_at >= since, Worker.state != WorkerStatus.STOPPED)
            )
    except Exception:  # no database, no schema: no factory
        return False
    finally:
        engine.dispose()
    return bool(alive)


def dataset_config(datasets: list[dict[str, Any]]) -> tuple[list[str], dict[str, int]]:
    """The scenarios and the sizes, seed and batch of a run whose plans come from
    ``datasets`` (:mod:`mentalsim.app.datasets`), one per scenario, all of one size."""
    scenarios, sizes = [], set()
    for dataset in datasets:
        info = dataset["campaign"]
        params = info["params"]
        if "initial" not in params:
            raise ReproductionError(f"data set {info['name']!r} was not a trained campaign")
        if info["scenario"] in scenarios:
            raise ReproductionError(f"two data sets of the {info['scenario']} scenario")
        scenarios.append(info["scenario"])
        sizes.add((params["max_scenes"], params["variants"], params["repetitions"],
                   params["batch"], params["seed"]))  # fmt: skip
    if len(sizes) != 1:
        raise ReproductionError(
            "data sets of different sizes, seeds or batches: reproduce them one at a time"
        )
    ((scenes, variants, repetitions, batch, seed),) = sizes
    return scenarios, {"scenes": scenes, "variants": variants, "repetitions": repetitions,
                       "batch": batch, "seed": seed}  # fmt: skip


def _load_datasets(sessions, config: Config, datasets: list[dict[str, Any]]) -> None:
    """Store each data set as its scenario's campaign, unless an interrupted run did already,
    with today's default training policy and feature encoding; its batches are then trained
    by the loop as if they had just been planned."""
    from mentalsim.app.datasets import load_dataset
    from mentalsim.factory.storage import Campaign
    from mentalsim.factory.training import Policy
    from mentalsim.features import DEFAULT_ENCODING

    for dataset in datasets:
        info = dataset["campaign"]
        name = config.campaign_name(info["scenario"])
        if info["name"] != name:
            raise ReproductionError(
                f"data set {info['name']!r} is not a campaign of this run ({name!r}): "
                "it was not made by mentalsim reproduce with these sizes"
            )
        with sessions() as session:
            if session.scalar(select(Campaign.id).where(Campaign.name == name)) is not None:
                continue
        params = info["params"] | asdict(Policy.named(None, None))
        load_dataset(sessions, dataset, params | {"feature_encoding": DEFAULT_ENCODING})


def _mode(local: bool, datasets: list[dict[str, Any]] | None) -> str:
    """Where the plans came from, for the report."""
    if not local:
        return "factory"
    if not datasets:
        return "local processes"
    names = ", ".join(d["campaign"]["name"] for d in datasets)
    return f"plans from the data set(s) {names} (nothing planned here)"


def _create_campaigns(sessions, config: Config, send) -> dict[str, int]:
    from mentalsim.factory.campaigns import create_campaign
    from mentalsim.factory.jobs import CampaignSpec
    from mentalsim.factory.storage import Campaign

    ids = {}
    for scenario in config.scenarios:
        name = config.campaign_name(scenario)
        with sessions() as session:
            known = session.scalar(select(Campaign.id).where(Campaign.name == name))
        if known is None:  # otherwise resume the campaign of an interrupted run
            spec = CampaignSpec(
                name=name,
                scenario=scenario,
                object_set=[],
                variants=config.variants,
                repetitions=config.repetitions,
                seed=config.seed,
                initial=config.initial,
                batch=config.batch,
                max_scenes=config.scenes,
            )
            known = create_campaign(sessions, spec, send=send).id
        ids[scenario] = known
    return ids


def _job_counts(sessions, campaign_ids: list[int]) -> dict[str, int]:
    from mentalsim.factory.storage import Job

    with sessions() as session:
        rows = session.execute(
            select(Job.status, func.count())
            .where(Job.campaign_id.in_(campaign_ids))
            .group_by(Job.status)
        ).all()
    return dict(rows)


def _finished(sessions, campaign_ids: list[int]) -> bool:
    from mentalsim.factory.campaigns import campaign_state
    from mentalsim.factory.storage import Campaign

    with sessions() as session:
        return all(
            campaign_state(session, session.get(Campaign, c))["finished"] for c in campaign_ids
        )


class _Progress:
    """A tqdm bar on a terminal; otherwise a line with the remaining-time estimate now and then."""

    def __init__(self, desc: str, *, expected: int, enabled: bool, say, every=_LINE_EVERY):
        self.bar = tqdm(desc=desc, unit="job", disable=not enabled, dynamic_ncols=True)
        self.desc, self.say, self.every = desc, say, every
        self.expected = expected  # all jobs of the run: later batches are enqueued as it goes
        self.started = self.last = time.monotonic()

    def show(self, done: int, total: int) -> None:
        total = max(total, self.expected)
        self.bar.total, self.bar.n = total, done
        self.bar.refresh()
        now = time.monotonic()
        if self.bar.disable and (now - self.last >= self.every or (total and done == total)):
            self.last = now
            elapsed = now - self.started
            left = elapsed / done * (total - done) if done else float("nan")
            remaining = "?" if done == 0 else _clock(left)
            self.say(f"  {self.desc}: {done}/{total} jobs, {_clock(elapsed)} elapsed, "
                     f"about {remaining} left")  # fmt: skip

    def close(self) -> None:
        self.bar.close()


def _run_local(pool, sessions, campaign_ids: list[int], bar) -> list[str]:
    """Execute the campaigns' jobs in ``pool`` and tick the loop here, as the trainer does."""
    from mentalsim.factory.campaigns import tick
    from mentalsim.factory.storage import Job, JobStatus

    outstanding: dict[int, Any] = {}
    events: list[str] = []
    while True:
        with sessions() as session:
            queued = session.scalars(
                select(Job.id).where(
                    Job.campaign_id.in_(campaign_ids), Job.status == JobStatus.QUEUED
                )
            ).all()
        for job_id in queued:
            if job_id not in outstanding:
                outstanding[job_id] = pool.apply_async(_execute, (job_id,))
        for job_id in [j for j, r in outstanding.items() if r.ready()]:
            outstanding.pop(job_id).get()  # a crash in a worker process surfaces here
        events += tick(sessions, send=None)
        counts = _job_counts(sessions, campaign_ids)
        bar.show(
            counts.get(JobStatus.DONE, 0) + counts.get(JobStatus.FAILED, 0), sum(counts.values())
        )
        if not outstanding and _finished(sessions, campaign_ids):
            return events
        time.sleep(_POLL)


def _wait_for_factory(sessions, campaign_ids: list[int], bar) -> None:
    from mentalsim.factory.storage import JobStatus

    while not _finished(sessions, campaign_ids):
        counts = _job_counts(sessions, campaign_ids)
        bar.show(
            counts.get(JobStatus.DONE, 0) + counts.get(JobStatus.FAILED, 0), sum(counts.values())
        )
        time.sleep(2.0)


# --- reading the numbers back ---------------------------------------------------------------


def _table2(sessions, campaign_ids: dict[str, int], names: dict[str, str]) -> dict[str, Any]:
    from mentalsim.factory.simulation_statistics import (
        PAPER_TABLE2,
        campaign_table2,
        stored_plans,
        table2,
    )

    out: dict[str, Any] = {"paper": PAPER_TABLE2, "scenarios": {}}
    with sessions() as session:
        everything = []
        for scenario, campaign_id in campaign_ids.items():
            out["scenarios"][scenario] = campaign_table2(session, names[scenario])
            for plans in stored_plans(session, campaign_id).values():
                everything += plans
        out["total"] = table2(everything)
    return out


def _showcase(sessions, name: str, scenes: int) -> list[dict[str, Any]]:
    """Figs. 11-12 of base scenes 0 and 1:
    :func:`mentalsim.factory.preference_patterns.campaign_patterns` (all samples of the scene's
    variants, the drawing of variant 0)."""
    from mentalsim.factory.preference_patterns import campaign_patterns

    with sessions() as session:
        return [campaign_patterns(session, name, index) for index in range(min(2, scenes))]


def tendencies(sessions, campaign_id: int, *, apart: float = _APART) -> dict[str, Any]:
    """Section 6.2.4's patterns over all samples of a campaign: of the object pairs that lie
    more than ``apart`` metres apart along z, y or x, the share in which the higher, the right
    (-y, the PR2's arm side) or the front (-x, nearer the robot) object is removed first."""
    from mentalsim.factory.storage import Sample, Scene, Variant

    counts = {"higher": [0, 0], "right": [0, 0], "front": [0, 0]}
    axes = {"higher": (2, 1.0), "right": (1, -1.0), "front": (0, -1.0)}
    with sessions() as session:
        rows = session.execute(
            select(Variant.scene_json, Sample.sequence)
            .join(Sample, Sample.variant_id == Variant.id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Scene.campaign_id == campaign_id, Sample.sequence.is_not(None))
        )
        for scene_json, sequence in rows:
            position = {o["id"]: o["position"] for o in scene_json["objects"]}
            rank = {o: k for k, o in enumerate(sequence)}
            for a, b in combinations(sorted(position), 2):
                first, other = (a, b) if rank[a] < rank[b] else (b, a)
                for name, (axis, sign) in axes.items():
                    gap = sign * (position[first][axis] - position[other][axis])
                    if abs(gap) > apart:
                        counts[name][0] += gap > 0
                        counts[name][1] += 1
    return {
        name: {"share_first": hits / pairs if pairs else None, "pairs": pairs}
        for name, (hits, pairs) in counts.items()
    }


def _fig13_task(task) -> list[dict[str, Any]]:
    """Fig. 13 for one scenario, number of scenes and samples per variant (:func:`fig13_rows`
    on the campaign's data, trained with its pair weights)."""
    from mentalsim.factory.storage import Campaign
    from mentalsim.factory.training import Policy, load_campaign_data

    campaign_id, size, samples, splits, seed = task
    key = ("fig13", campaign_id)
    if key not in _CHILD:
        with _child_sessions()() as session:
            _CHILD[key] = (
                load_campaign_data(session, campaign_id, up_to_batch=10**9, include_rejected=True),
                Policy.of(session.get(Campaign, campaign_id).params).pair_weights,
            )
    data, pair_weights = _CHILD[key]
    return fig13_rows(data, size, samples, splits, seed, pair_weights=pair_weights)


def fig13_rows(
    data, size: int, samples: int, splits: int, seed: int, *, pair_weights: str = "none"
) -> list[dict[str, Any]]:
    """Fig. 13 (Section 6.2.6) on a campaign's data (``training.CampaignData``, every sample):
    the first ``size`` scenes with samples, ``splits`` random 2:1 splits of them, one fit each
    on ``samples`` samples per training variant, scored (median tau_w over the test scenes) with
    the four voting/weight configurations; one row per split and configuration, with the mean
    of the test variants' :func:`~mentalsim.factory.training.regret_bounds` (None without
    regrets)."""
    from mentalsim.factory.training import fit_ranker, reference_rankings, regret_bounds, score

    usable = [s for s in data.scenes if s.sequences][:size]
    out = []
    if len(usable) < 3:
        return out
    n_test = max(1, round(len(usable) / 3))
    for split in range(splits):
        rng = np.random.default_rng(np.random.SeedSequence([seed, _FIG13_STREAM, size, split]))
        test = set(rng.permutation(len(usable))[:n_test].tolist())
        scenes = [
            replace(s, split="test")
            if k in test
            else replace(s, split="train", sequences=[q[:samples] for q in s.sequences])
            for k, s in enumerate(usable)
        ]
        split_data = replace(data, scenes=scenes)
        model = fit_ranker(split_data, pair_weights)
        references = reference_rankings(split_data)
        for voting in ("soft", "binary"):
            for weights in (None, "training"):
                model.set_params(voting=voting, preference_weights=weights)
                result = score(model, references)
                bounds = regret_bounds(model, [scene for scene, _, _ in references])
                out.append(
                    {
                        "scenes": len(usable),
                        "samples": samples,
                        "split": split,
                        "voting": voting,
                        "weights": weights is not None,
                        "tau_w": result.median,
                        "regret": float(bounds.mean()) if len(bounds) else None,
                    }
                )
    return out


_DRAW_TRIES, _REDRAW = 3, 7  # noise draws tried per damage run; the stream marking a redraw


def _damage_task(task) -> dict[str, Any]:
    """One test scene and strategy: ``executions`` runs with fresh noise (common random numbers:
    the k-th run of every strategy on a scene draws the same noise; a draw whose noisy world
    does not settle, an object falling out before the first removal, is replaced by the next,
    for every strategy alike)."""
    from mentalsim.damage import BASELINES, execute
    from mentalsim.errors import SceneError
    from mentalsim.scene import parse_scene

    scenario_number, index, scene_json, strategy, sequence, executions, seed = task
    scene = parse_scene(scene_json)
    costs, lost, failures, orders = [], [], [], []
    for k in range(executions):
        for attempt in range(_DRAW_TRIES):  # a draw whose world does not settle: the next one
            stream = [seed, _DAMAGE_STREAM, scenario_number, index, k]
            stream += [_REDRAW, attempt] if attempt else []
            order = sequence
            if order is None:
                choice = np.random.default_rng(np.random.SeedSequence([*stream, 1]))
                order = BASELINES[strategy](scene, choice)
            try:  # the same draws fail for every strategy: settling comes before any removal
                run = execute(
                    scene, list(order), rng=np.random.default_rng(np.random.SeedSequence(stream))
                )
                break
            except SceneError:
                continue
        else:
            continue  # no draw settled: the scene has one run fewer, for every strategy
        costs.append(float(run.cost))
        lost.append(len(run.lost))
        failures.append(len(run.failures))
        orders.append(list(order))
    return {
        "scene": index,
        "strategy": strategy,
        "costs": costs,
        "lost": lost,
        "failures": failures,
        "orders": orders,
    }


def _damage_tasks(sessions, number: int, campaign_id: int, config: Config) -> list[tuple]:
    """Per test scene (variant 0): the learned order, the planner's order and the baselines."""
    from mentalsim.factory.registry import current_champion
    from mentalsim.factory.storage import Campaign, Features, Sample, Scene, Variant
    from mentalsim.metrics import ranks_to_order

    tasks = []
    with sessions() as session:
        campaign = session.get(Campaign, campaign_id)
        model = current_champion(session, campaign.object_set)
        rows = session.execute(
            select(Scene.index, Variant.id, Variant.scene_json)
            .join(Variant, Variant.scene_id == Scene.id)
            .where(Scene.campaign_id == campaign_id, Scene.split == "test", Variant.variant == 0)
            .order_by(Scene.index)
        ).all()
        for index, variant_id, scene_json in rows:
            sequences = session.scalars(
                select(Sample.sequence)
                .where(Sample.variant_id == variant_id, Sample.sequence.is_not(None))
                .order_by(Sample.repetition)
            ).all()
            features = session.get(Features, variant_id)
            if not sequences or features is None:
                continue
            counts = Counter(map(tuple, sequences))
            planner = list(max(counts, key=counts.__getitem__))  # the first of a tie
            orders = {"planner": planner}
            if model is not None and model.feature_names_in_ == features.names:
                ranks = model.predict(np.asarray([features.values], dtype=float))[0]
                orders["learned"] = [features.labels[k] for k in ranks_to_order(ranks)]
            for strategy in STRATEGIES:
                if strategy in orders or strategy not in ("learned", "planner"):
                    task = (number, index, scene_json, strategy, orders.get(strategy))
                    tasks.append((*task, config.executions, config.seed))
    return tasks


RUN_CAP = 50.0  # a damage run's cost is capped here: one fall does not decide a mean
_BOOTSTRAP = 2000  # resamples of the test scenes for the 95 % intervals


def summarise_damage(runs: list[dict[str, Any]], *, seed: int = 0) -> dict[str, Any]:
    """Per strategy: the mean cost of its executions with each run capped at ``RUN_CAP`` and
    uncapped, a 95 % interval of the capped mean bootstrapped over the test scenes (the runs
    of one scene are not independent), lost objects per run, and per scene against the
    planner."""
    out: dict[str, Any] = {}
    rng = np.random.default_rng(seed)
    for strategy in STRATEGIES:
        mine = sorted((r for r in runs if r["strategy"] == strategy), key=lambda r: r["scene"])
        if not mine:
            continue
        costs = np.array([c for r in mine for c in r["costs"]], dtype=float)
        capped = [float(np.mean(np.minimum(r["costs"], RUN_CAP))) for r in mine]
        means = rng.choice(capped, size=(_BOOTSTRAP, len(capped))).mean(axis=1)
        low, high = np.percentile(means, [2.5, 97.5])
        out[strategy] = {
            "executions": len(costs),
            "scenes": len(mine),
            "capped_mean": float(np.mean(capped)),
            "capped_ci95": [float(low), float(high)],
            "mean": float(np.mean(costs)),
            "std": float(np.std(costs, ddof=1)) if len(costs) > 1 else 0.0,
            "median_scene": float(np.median(capped)),
            "lost_per_execution": float(np.mean([x for r in mine for x in r["lost"]])),
            "failures_per_execution": float(np.mean([x for r in mine for x in r["failures"]])),
        }
    planner = {
        r["scene"]: np.mean(np.minimum(r["costs"], RUN_CAP))
        for r in runs
        if r["strategy"] == "planner"
    }
    for strategy, entry in out.items():  # per scene: the strategy's capped mean minus the planner's
        diffs = [
            np.mean(np.minimum(r["costs"], RUN_CAP)) - planner[r["scene"]]
            for r in runs
            if r["strategy"] == strategy and r["scene"] in planner
        ]
        entry["minus_planner_mean"] = float(np.mean(diffs)) if diffs else None
        entry["worse_than_planner_scenes"] = int(sum(d > 0 for d in diffs))
    return out


# --- time estimate ----------------------------------------------------------------------------


def estimate_seconds(config: Config, seconds_per_plan: dict[str, float]) -> float:
    """Planning time (measured seconds per plan x plans / processes) plus the damage runs
    (about a plan's time each); training, features and figures add a little."""
    total = 0.0
    for scenario in config.scenarios:
        plans = config.scenes * config.variants * config.repetitions
        damage = round(config.scenes / 3) * len(STRATEGIES) * config.executions
        total += (plans + damage) * seconds_per_plan[scenario]
    return total / config.workers


def _plan_seconds_in_run(sessions, campaign_ids: dict[str, int]) -> dict[str, float]:
    """Seconds per plan this run's jobs took (planning and features, on a worker's core)."""
    from mentalsim.factory.storage import Job, JobStatus, Sample

    out = {}
    with sessions() as session:
        for scenario, campaign_id in campaign_ids.items():
            seconds = session.scalar(
                select(func.sum(Job.seconds)).where(
                    Job.campaign_id == campaign_id, Job.status == JobStatus.DONE
                )
            )
            plans = session.scalar(
                select(func.count())
                .select_from(Sample)
                .join(Job, Job.id == Sample.job_id)
                .where(Job.campaign_id == campaign_id)
            )
            if seconds and plans:
                out[scenario] = float(seconds) / plans
    return out


def _clock(seconds: float) -> str:
    return str(timedelta(seconds=round(seconds)))


# --- the whole run ----------------------------------------------------------------------------


def run(
    config: Config,
    out: Path,
    *,
    database_url: str | None = None,
    send=None,
    datasets: list[dict[str, Any]] | None = None,
    progress: bool = True,
    say=_SAY,
) -> dict[str, Any]:
    """Run the experiments of ``config``; returns the results (see the module docstring).

    ``database_url`` and ``send``: a running factory's database and a sender of job ids to its
    broker (its workers and trainer do the planning and training); by default a SQLite
    database ``out/reproduce.db`` and local processes. ``datasets``: planned data sets
    (:func:`mentalsim.app.datasets.read_dataset`, see :func:`dataset_config`) whose plans are
    used instead of planning, trained under today's defaults (local runs only).
    """
    config.check()
    out.mkdir(parents=True, exist_ok=True)
    local = database_url is None
    url = database_url or f"sqlite:///{(out / 'reproduce.db').absolute()}"
    started = time.perf_counter()
    phases: dict[str, float] = {}
    # the pool forks before this process opens a database or a pybullet client
    pool = get_context("fork").Pool(config.workers, initializer=_init_child, initargs=(url,))
    try:
        t = time.perf_counter()
        per_plan = calibrate(pool, config.seed)
        full = replace(config, scenarios=SCENARIOS, **FULL)
        estimate, estimate_full = (
            estimate_seconds(config, per_plan),
            estimate_seconds(full, per_plan),
        )
        phases["calibration"] = time.perf_counter() - t
        _announce(config, per_plan, estimate, estimate_full, url, local, say)
        engine, sessions = _open_database(url, local)
        t = time.perf_counter()
        campaign_ids = _plan_and_train(pool, sessions, config, datasets, send, local, progress, say)
        phases["planning_and_training"] = time.perf_counter() - t
        in_run = _plan_seconds_in_run(sessions, campaign_ids)
        experiments = _experiments(pool, sessions, config, campaign_ids, phases, progress)
        engine.dispose()
    finally:
        pool.terminate()
        pool.join()
    actual = time.perf_counter() - started
    say(f"mentalsim reproduce: done in {_clock(actual)} (estimated {_clock(estimate)})")
    if set(in_run) == set(SCENARIOS):
        say(f"  the full run, from this run's planning times: estimated "
            f"{_clock(estimate_seconds(full, per_plan | in_run))}")  # fmt: skip
    return {
        "config": asdict(config) | {"initial": config.initial, "processes": config.workers},
        "database": url if local else "the running factory's DATABASE_URL",
        "mode": _mode(local, datasets),
        "timing": {
            "seconds_per_plan": per_plan,
            "estimated_seconds": estimate,
            "estimated_full_run_seconds": estimate_full,
            "seconds_per_plan_in_run": in_run,
            "estimated_full_run_seconds_from_this_run": (
                estimate_seconds(full, per_plan | in_run) if set(in_run) == set(SCENARIOS) else None
            ),
            "actual_seconds": actual,
            "phases": phases,
            "cpu_count": os.cpu_count(),
            "load_average_at_end": list(os.getloadavg()),
        },
        **experiments,
    }


def _announce(
    config: Config, per_plan: dict[str, float], estimate: float, estimate_full: float,
    url: str, local: bool, say,
) -> None:  # fmt: skip
    """Say the measured planning times, the estimates of this run and the full run, and the
    database, before the run."""
    say(
        "mentalsim reproduce: measured "
        + ", ".join(f"{s} {v:.3f} s/plan" for s, v in per_plan.items())
        + f" on {config.workers} process(es)"
    )
    say(
        f"  this run: {len(config.scenarios)} scenario(s) x {config.scenes} scenes x "
        f"{config.variants} variants x {config.repetitions} repetitions, estimated "
        f"{_clock(estimate)}"
    )
    say(f"  the full run (80 x 5 x 100, both scenarios): estimated {_clock(estimate_full)}")
    say(f"  database {redacted(url)}" + ("" if local else " (a running factory does the work)"))


def _open_database(url: str, local: bool) -> tuple[Any, Any]:
    """The migrated database at ``url``: its engine and sessions; in a local run the jobs an
    interrupted run left running are queued again."""
    from mentalsim.factory.jobs import reap_stale_jobs
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    migrate(url, shipped_champions=False)
    engine = make_engine(url)
    sessions = make_sessions(engine)
    if local:
        reap_stale_jobs(sessions, stale_after=0)  # jobs of an interrupted run: again
    return engine, sessions


def _plan_and_train(
    pool, sessions, config: Config, datasets, send, local: bool, progress: bool, say
) -> dict[str, int]:
    """Create the campaigns (their plans loaded from ``datasets`` if given) and plan and train
    them: locally in ``pool``, else by the running factory that ``send`` queues jobs for;
    returns the campaign ids by scenario."""
    if datasets:
        _load_datasets(sessions, config, datasets)
    campaign_ids = _create_campaigns(sessions, config, None if local else send)
    expected = len(config.scenarios) * config.scenes * config.variants
    bar = _Progress("planning", expected=expected, enabled=progress, say=say)
    try:
        if local:
            _run_local(pool, sessions, list(campaign_ids.values()), bar)
        else:
            _wait_for_factory(sessions, list(campaign_ids.values()), bar)
    finally:
        bar.close()
    return campaign_ids


def _experiments(
    pool, sessions, config: Config, campaign_ids: dict[str, int], phases: dict[str, float],
    progress: bool,
) -> dict[str, Any]:  # fmt: skip
    """The experiments read back from the planned and trained campaigns: the jobs' states,
    Table 2, the showcase scenes and patterns, Figs. 13 and 14 and the damage; the seconds
    of the timed ones go into ``phases``."""
    from mentalsim.factory.campaigns import learning_curve
    from mentalsim.factory.storage import Job, JobStatus

    names = {s: config.campaign_name(s) for s in campaign_ids}

    t = time.perf_counter()
    table2 = _table2(sessions, campaign_ids, names)
    showcase = {s: _showcase(sessions, names[s], config.scenes) for s in campaign_ids}
    patterns = {s: tendencies(sessions, c) for s, c in campaign_ids.items()}
    phases["table2_and_showcase"] = time.perf_counter() - t

    t = time.perf_counter()
    fig13 = _fig13(pool, campaign_ids, config, progress)
    phases["fig13"] = time.perf_counter() - t

    jobs = {s: _job_counts(sessions, [c]) for s, c in campaign_ids.items()}
    with sessions() as session:
        failures = {
            s: sorted(set(session.scalars(
                select(Job.error).where(Job.campaign_id == c, Job.status == JobStatus.FAILED)
            )))
            for s, c in campaign_ids.items()
        }  # fmt: skip

    with sessions() as session:
        fig14 = {s: learning_curve(session, names[s]) for s in campaign_ids}

    t = time.perf_counter()
    damage = _damage(pool, sessions, campaign_ids, config, progress)
    phases["damage"] = time.perf_counter() - t
    return {
        "jobs": {s: {"counts": jobs[s], "failures": failures[s]} for s in jobs},
        "table2": table2,
        "showcase": showcase,
        "tendencies": patterns,
        "fig13": fig13,
        "fig14": fig14,
        "damage": damage,
    }


def _fig13(pool, campaign_ids: dict[str, int], config: Config, progress: bool) -> dict[str, list]:
    """Fig. 13's rows by scenario: every box (scenes, samples per variant) of every campaign,
    its random splits scored in ``pool`` (:func:`_fig13_task`)."""
    tasks = [
        (c, size, samples, config.splits, config.seed)
        for c in campaign_ids.values()
        for size in config.sizes()
        for samples in config.sample_levels()
    ]
    scenario_of = {c: s for s, c in campaign_ids.items()}
    fig13: dict[str, list] = {s: [] for s in campaign_ids}
    bar = tqdm(total=len(tasks), desc="Fig. 13", unit="box", disable=not progress)
    with bar:
        for task, rows in zip(tasks, pool.imap(_fig13_task, tasks), strict=True):
            fig13[scenario_of[task[0]]] += rows
            bar.update()
    return fig13


def _damage(
    pool, sessions, campaign_ids: dict[str, int], config: Config, progress: bool
) -> dict[str, Any]:
    """The damage by scenario: every strategy's executions on the test scenes, run in ``pool``
    (:func:`_damage_task`), and their summary."""
    damage: dict[str, Any] = {}
    for number, (scenario, campaign_id) in enumerate(campaign_ids.items()):
        tasks = _damage_tasks(sessions, number, campaign_id, config)
        bar = tqdm(total=len(tasks), desc=f"damage {scenario}", disable=not progress)
        runs = []
        with bar:
            for result in pool.imap_unordered(_damage_task, tasks):
                runs.append(result)
                bar.update()
        runs.sort(key=lambda r: (r["scene"], STRATEGIES.index(r["strategy"])))
        damage[scenario] = {"summary": summarise_damage(runs), "runs": runs}
    return damage
