"""Planned data sets: a campaign's plans in one compact file, replayed through the trainer.

Planning is the expensive part of the self-supervised loop (Section 5, Algorithm 4); training
is not. :func:`export_campaign` writes what a campaign's workers planned (its parameters and,
per base scene, its split and batch and per variant the scene, the features, the nominal pair
regrets and every planning repetition) as gzip-compressed JSON, no pickle. :func:`replay`
loads such a file into a fresh SQLite database and runs the trainer's own
:func:`mentalsim.factory.training.retrain` batch by batch, as the trainer service does after each
planned batch (initial batch, then batches, each gated), under a training policy that may
differ from the recorded one: what the gate does with rejected samples, the pair weights, the
feature encoding (features are then computed again from the stored scenes) and the batch
size. It reports the learning curve (Fig. 14, Section 6.2.7), its least-squares slope, the
share of fitted models promoted, the final champion and a Fig. 13 point (Section 6.2.6).

Format ``mentalsim.dataset`` version 1 (see ``docs/datasets.md``): a variant's samples are
stored column by column, and sequences (and lost objects) as strings of label indices into the
variant's ``labels`` (its canonical label order: ``"2013"`` is labels 2, 0, 1, 3 in that order).
"""

from __future__ import annotations

import gzip
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import insert, select
from sqlalchemy.orm import Session, sessionmaker
from tqdm import tqdm

from mentalsim.errors import MentalsimError
from mentalsim.factory.storage import Campaign, Features, Job, JobStatus, Sample, Scene, Variant
from mentalsim.planner import PRUNE_CATEGORIES, pruned_counts

FORMAT = "mentalsim.dataset"
FORMAT_VERSION = 1
_DIGITS = "0123456789abcdefghijklmnopqrstuvwxyz"  # label indices in sequence strings
#: A sample's columns in the file, beside ``sequence`` and ``lost`` (index strings), ``relaxed``
#: (0/1) and ``pruned`` (counts in ``PRUNE_CATEGORIES`` order).
_COLUMNS = (
    "repetition", "cost", "node_costs", "second_cost", "second_node_costs", "total_nodes",
    "simulated_nodes", "significant_nodes", "seconds",
)  # fmt: skip
_SECONDS_DIGITS = 4  # a sample's planning time, to 0.1 ms: a fifth of the file at full precision
FIG13_SPLITS = 5  # random 2:1 splits of the replay's Fig. 13 point
_FIG13_SEED = 0


class DatasetError(MentalsimError):
    """A data set file cannot be read or written, or cannot be replayed as asked."""


# --- export -----------------------------------------------------------------------------------


def _unfinished_scenes(session: Session, campaign_id: int) -> set[int]:
    """Ids of the campaign's scenes with a job still queued or running."""
    return set(session.scalars(
        select(Variant.scene_id)
        .join(Job, Job.variant_id == Variant.id)
        .where(Job.campaign_id == campaign_id)
        .where(Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)))
    ))  # fmt: skip


def export_campaign(session: Session, name: str, *, features: bool = True) -> dict[str, Any]:
    """The data set of campaign ``name``: its parameters and, per base scene in index order,
    index, split, batch and its variants (scene, labels, features unless ``features`` is False,
    pair regrets, samples in repetition order). The gate's ``rejected`` flags are not part of
    it: a replay decides them again.

    Only what is planned is exported: a scene with a job still queued or running is left out,
    and of a trained campaign every batch from the first such one on, so a campaign still
    being planned exports as a **partial** data set of its first batches
    (``dataset["partial"]``), which ``mentalsim reproduce --dataset`` continues."""
    from mentalsim.factory.campaigns import find_campaign

    campaign = find_campaign(session, name)
    rows = session.execute(
        select(Scene, Variant)
        .join(Variant, Variant.scene_id == Scene.id)
        .where(Scene.campaign_id == campaign.id)
        .order_by(Scene.index, Variant.variant)
    ).all()
    unfinished = _unfinished_scenes(session, campaign.id)
    if unfinished and "initial" in (campaign.params or {}):
        first = min(scene.batch for scene, _ in rows if scene.id in unfinished)
        rows = [(scene, variant) for scene, variant in rows if scene.batch < first]
    else:
        rows = [(scene, variant) for scene, variant in rows if scene.id not in unfinished]
    variant_ids = [variant.id for _, variant in rows]
    stored = {
        f.variant_id: f
        for f in session.scalars(select(Features).where(Features.variant_id.in_(variant_ids)))
    }
    samples: dict[int, list[Sample]] = {}
    for sample in session.scalars(
        select(Sample)
        .where(Sample.variant_id.in_(variant_ids))
        .order_by(Sample.variant_id, Sample.repetition)
    ):
        samples.setdefault(sample.variant_id, []).append(sample)
    names = next((f.names for f in stored.values()), None)
    scenes: dict[int, dict[str, Any]] = {}
    for scene, variant in rows:
        entry = scenes.setdefault(
            scene.index,
            {"index": scene.index, "split": scene.split, "batch": scene.batch, "variants": []},
        )
        found, planned = stored.get(variant.id), samples.get(variant.id, [])
        if found is not None:
            labels = found.labels
        else:  # no features: a failed job's variant, or samples of a work without features
            labels = _scene_labels(variant.scene_json) if planned else []
        record: dict[str, Any] = {"variant": variant.variant, "scene": variant.scene_json,
                                  "labels": labels}  # fmt: skip
        if found is not None:
            if found.names != names:
                raise DatasetError(f"campaign {name!r} mixes feature encodings: cannot export")
            if features:
                record["features"] = found.values
            record["pair_regret"] = found.pair_regret
        record["samples"] = _sample_columns(planned, labels)
        entry["variants"].append(record)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "campaign": {
            "name": campaign.name,
            "scenario": campaign.scenario,
            "object_set": campaign.object_set,
            "params": campaign.params,
        },
        "feature_names": names if features else None,
        "partial": bool(unfinished),
        "scenes": list(scenes.values()),
    }


def _scene_labels(scene_json: dict[str, Any]) -> list[str]:
    from mentalsim.scene import parse_scene

    return parse_scene(scene_json).ids


def _indices(ids: list[str] | None, position: dict[str, int]) -> str | None:
    return None if ids is None else "".join(_DIGITS[position[i]] for i in ids)


def _sample_columns(samples: list[Sample], labels: list[str]) -> dict[str, list]:
    if len(labels) > len(_DIGITS):
        raise DatasetError(f"a variant has {len(labels)} objects; the format holds up to 36")
    position = {object_id: k for k, object_id in enumerate(labels)}
    columns: dict[str, list] = {name: [getattr(s, name) for s in samples] for name in _COLUMNS}
    columns["seconds"] = [round(t, _SECONDS_DIGITS) for t in columns["seconds"]]
    columns["sequence"] = [_indices(s.sequence, position) for s in samples]
    columns["lost"] = [_indices(s.lost, position) for s in samples]
    columns["relaxed"] = [int(s.relaxed) for s in samples]
    columns["pruned"] = [list(pruned_counts(s.pruned).values()) for s in samples]
    return columns


def write_dataset(dataset: dict[str, Any], path: str | Path) -> int:
    """Write ``dataset`` as gzip-compressed strict JSON; returns the file's size in bytes."""
    text = json.dumps(dataset, separators=(",", ":"), allow_nan=False)
    try:
        with gzip.open(path, "wt", encoding="utf-8", compresslevel=9) as stream:
            stream.write(text)
    except OSError as error:
        raise DatasetError(f"cannot write {path}: {error}") from None
    return Path(path).stat().st_size


def read_dataset(path: str | Path) -> dict[str, Any]:
    """A data set written by :func:`write_dataset`; a :class:`DatasetError` names the problem."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as stream:
            dataset = json.load(stream)
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"cannot read data set {path}: {error}") from None
    if not isinstance(dataset, dict) or dataset.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a mentalsim data set: 'format' must be {FORMAT!r}")
    if dataset.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: data set format_version {dataset.get('format_version')!r} is not "
            f"supported (this version reads {FORMAT_VERSION})"
        )
    try:
        for scene in dataset["scenes"]:
            for variant in scene["variants"]:
                columns = variant["samples"]
                lengths = {len(columns[k]) for k in (*_COLUMNS, "sequence", "lost", "pruned")}
                if len(lengths) != 1:
                    raise DatasetError(
                        f"{path}: scene {scene['index']} variant {variant['variant']}: sample "
                        "columns of different lengths"
                    )
        dataset["campaign"]["params"]["repetitions"]  # noqa: B018 - the campaign's
    except (KeyError, TypeError) as error:
        raise DatasetError(f"{path}: invalid data set: missing or malformed {error}") from None
    return dataset


# --- replay -----------------------------------------------------------------------------------


def load_dataset(
    sessions: sessionmaker,
    dataset: dict[str, Any],
    params: dict[str, Any] | None = None,
    *,
    progress: bool = False,
) -> int:
    """Store the data set as a campaign whose jobs are all finished; returns its id.

    ``params`` replace the recorded campaign parameters (default: the recorded ones); the
    features are computed again from the stored scenes when ``params["feature_encoding"]`` is
    not the recorded encoding or the file has none, and the scenes are put in the batches of
    ``params`` (``initial``, ``batch``, ``max_scenes``).
    """
    from mentalsim.factory.campaigns import batch_count, batch_range

    params = params or dataset["campaign"]["params"]
    names = dataset.get("feature_names")
    recorded = dataset["campaign"]["params"].get("feature_encoding", "paper")
    encoding = params.get("feature_encoding", "paper")  # "paper": made before encodings
    recompute = names is None or recorded != encoding
    batches = (
        {i: b for b in range(batch_count(params)) for i in batch_range(params, b)}
        if "initial" in params
        else {}
    )
    info = dataset["campaign"]
    variants = [(s, v) for s in dataset["scenes"] for v in s["variants"]]
    bar = tqdm(variants, desc="features", unit="variant", disable=not (progress and recompute))
    with sessions.begin() as session:
        campaign = Campaign(name=info["name"], scenario=info["scenario"],
                            object_set=info["object_set"], params=params)  # fmt: skip
        session.add(campaign)
        session.flush()
        scene_rows, features, samples = {}, [], []
        for scene, record in bar:
            if scene["index"] not in scene_rows:
                row = Scene(campaign_id=campaign.id, index=scene["index"], split=scene["split"],
                            batch=batches.get(scene["index"], scene["batch"]))  # fmt: skip
                session.add(row)
                session.flush()
                scene_rows[scene["index"]] = row.id
            columns = record["samples"]
            variant = Variant(scene_id=scene_rows[scene["index"]], variant=record["variant"],
                              scene_json=record["scene"])  # fmt: skip
            session.add(variant)
            session.flush()
            status = JobStatus.DONE if columns["repetition"] else JobStatus.FAILED
            job = Job(variant_id=variant.id, campaign_id=campaign.id, status=status)
            session.add(job)
            session.flush()
            labels, values = record["labels"], record.get("features")
            if recompute and columns["repetition"]:  # a failed variant had no features either
                names, values = _features(record["scene"], encoding)
            if values is not None:
                regret = record.get("pair_regret")
                features.append({"variant_id": variant.id, "labels": labels, "names": names,
                                 "values": values, "pair_regret": regret})  # fmt: skip
            samples += _sample_rows(columns, labels, variant.id, job.id)
        if features:
            session.execute(insert(Features), features)
        if samples:
            session.execute(insert(Sample), samples)
    return campaign.id


def _features(scene_json: dict[str, Any], encoding: str) -> tuple[list[str], list[float]]:
    from mentalsim.features import scene_features
    from mentalsim.scene import parse_scene

    features = scene_features(parse_scene(scene_json), encoding=encoding)
    return list(features.names), features.values.tolist()


def _sample_rows(columns, labels, variant_id: int, job_id: int) -> list[dict[str, Any]]:
    def ids(text: str | None) -> list[str] | None:
        return None if text is None else [labels[_DIGITS.index(c)] for c in text]

    rows = []
    for k in range(len(columns["repetition"])):
        row = {name: columns[name][k] for name in _COLUMNS}
        row.update(
            variant_id=variant_id,
            job_id=job_id,
            sequence=ids(columns["sequence"][k]),
            lost=ids(columns["lost"][k]),
            relaxed=bool(columns["relaxed"][k]),
            pruned=dict(zip(PRUNE_CATEGORIES, columns["pruned"][k], strict=True)),
            rejected=False,
        )
        rows.append(row)
    return rows


def replay(
    dataset: dict[str, Any],
    *,
    rejected_samples: str | None = None,
    pair_weights: str | None = None,
    encoding: str | None = None,
    batch: int | None = None,
    splits: int = FIG13_SPLITS,
    model_out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Replay ``dataset`` through the trainer under a policy (each option None: the recorded
    one) in a fresh temporary SQLite database; see the module docstring for what it reports.

    ``batch`` re-batches the scenes after the initial ones (retrain after every ``batch``
    scenes); ``splits`` random 2:1 splits give the Fig. 13 point (0: none); ``model_out``
    receives the final champion's model JSON.
    """
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    policy, params = _replay_policy(
        dataset, rejected_samples, pair_weights, encoding, batch, splits
    )
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mentalsim-replay-") as directory:
        url = f"sqlite:///{Path(directory) / 'replay.db'}"
        migrate(url, shipped_champions=False)  # the loop from no model, as it was run
        engine = make_engine(url)
        try:
            sessions = make_sessions(engine)
            campaign_id = load_dataset(sessions, dataset, params, progress=progress)
            loaded = time.perf_counter()
            outcomes = _retrain_batches(sessions, campaign_id, progress)
            trained = time.perf_counter()
            final, fig13 = _replay_final(
                sessions, campaign_id, dataset, outcomes, params, policy, splits, model_out
            )
        finally:
            engine.dispose()
    return _replay_report(
        dataset, policy, params, outcomes, final, fig13, times=(started, loaded, trained)
    )


def _replay_policy(dataset, rejected_samples, pair_weights, encoding, batch, splits):
    """The replay's training policy and campaign parameters: the recorded ones, each option
    that is not None replacing its recorded value; a :class:`DatasetError` if ``dataset`` was
    not trained in batches or ``batch`` or ``splits`` is out of range."""
    from mentalsim.factory.training import Policy
    from mentalsim.features import check_encoding

    recorded = dataset["campaign"]["params"]
    if "initial" not in recorded:
        raise DatasetError(
            f"campaign {dataset['campaign']['name']!r} was only planned (mentalsim enqueue), "
            "not trained in batches: nothing to replay"
        )
    was = Policy.of(recorded)
    policy = Policy.named(
        was.rejected_samples if rejected_samples is None else rejected_samples,
        was.pair_weights if pair_weights is None else pair_weights,
    )
    if batch is not None and batch < 1:
        raise DatasetError(f"--batch must be a positive number of scenes, got {batch}")
    if splits < 0:
        raise DatasetError(f"--splits must be 0 or more, got {splits}")
    params = dict(recorded) | {
        "rejected_samples": policy.rejected_samples,
        "pair_weights": policy.pair_weights,
        "feature_encoding": check_encoding(encoding or recorded.get("feature_encoding", "paper")),
        "batch": int(batch or recorded["batch"]),
    }
    return policy, params


def _retrain_batches(sessions, campaign_id: int, progress: bool) -> list:
    """Retrain campaign ``campaign_id`` after each of its batches in order, as the trainer
    service does: the outcome of each (:func:`mentalsim.factory.training.retrain`)."""
    from mentalsim.factory.training import retrain

    with sessions() as session:
        batches = sorted(set(session.scalars(
            select(Scene.batch).where(Scene.campaign_id == campaign_id))))  # fmt: skip
    outcomes = []
    for number in tqdm(batches, desc="retrain", unit="batch", disable=not progress):
        outcome = retrain(sessions, campaign_id, number)
        if outcome is None:  # only another trainer in this database could cause it
            raise DatasetError(f"batch {number}: the retrain recorded nothing")
        outcomes.append(outcome)
    return outcomes


def _replay_final(sessions, campaign_id, dataset, outcomes, params, policy, splits, model_out):
    """The replay's final champion (:func:`_final`, with the gate's last tau_w median) and its
    Fig. 13 point (:func:`_fig13`), judged on every sample of the campaign."""
    from mentalsim.factory.registry import champion_row
    from mentalsim.factory.training import load_campaign_data
    from mentalsim.scene import object_set_key

    with sessions() as session:  # every sample: the same test scenes for every policy
        data = load_campaign_data(session, campaign_id, up_to_batch=10**9, include_rejected=True)
        row = champion_row(session, object_set_key(dataset["campaign"]["object_set"]))
    last = outcomes[-1] if outcomes else None
    gate = None if last is None else (last.median if last.promoted else last.champion_median)
    final = {"tau_w_median": gate} | _final(row, data, model_out)
    fig13 = _fig13(data, int(params["repetitions"]), splits, policy.pair_weights)
    return final, fig13


def _replay_report(dataset, policy, params, outcomes, final, fig13, *, times):
    """What :func:`replay` returns: the policy, the learning curve batch by batch, its slope,
    the share of fitted models promoted, the final champion, the Fig. 13 point and the times
    (``times``: the ``time.perf_counter()`` readings at the start, loaded and trained)."""
    from mentalsim.factory.campaigns import batch_range
    from mentalsim.factory.overview import best_fit_line

    started, loaded, trained = times
    planned = [batch_range(params, o.batch).stop for o in outcomes]
    line = best_fit_line(planned, [o.median for o in outcomes])
    fitted = [o for o in outcomes[1:] if o.retrained and o.version is not None]
    return {
        "campaign": dataset["campaign"]["name"],
        "scenario": dataset["campaign"]["scenario"],
        "scenes": len(dataset["scenes"]),
        "policy": {
            "rejected_samples": policy.rejected_samples,
            "pair_weights": policy.pair_weights,
            "feature_encoding": params["feature_encoding"],
            "batch": params["batch"],
        },
        "batches": [
            {
                "batch": o.batch,
                "scenes_planned": scenes,
                "training_scenes": o.training_scenes,
                "tau_w_median": o.median,
                "champion_tau_w_median": o.champion_median,
                "promoted": o.promoted,
                "retrained": o.retrained,
                "model_version": o.version,
                "reason": o.reason,
            }
            for o, scenes in zip(outcomes, planned, strict=True)
        ],
        "fig14_slope": None if line is None else line["slope"],
        "promoted_share": (sum(o.promoted for o in fitted) / len(fitted)) if fitted else None,
        "final": final,
        "fig13": fig13,
        "seconds": {
            "load": round(loaded - started, 3),
            "retrain": round(trained - loaded, 3),
            "all": round(time.perf_counter() - started, 3),
        },
    }


def _final(row, data, model_out) -> dict[str, Any]:
    """The final champion: its version and training scenes, its tau_w median on all the test
    scenes of the data set (also those a discarding gate left out), and the damage its orders
    do at least on their variants (``training.regret_bounds``): the mean and the share of at
    least ``cost.LOST_COST`` (as bad as losing an object)."""
    from mentalsim.cost import LOST_COST
    from mentalsim.factory.training import reference_rankings, regret_bounds, score
    from mentalsim.ranking import PairwiseRanker

    if row is None:
        return {"model_version": None, "training_scenes": None}
    model = PairwiseRanker.from_dict(row.model)
    if model_out is not None:
        model.save(model_out)
    bounds = regret_bounds(model, data.split("test"))
    return {
        "model_version": row.version,
        "training_scenes": row.training_scenes,
        "tau_w_median_all_test_scenes": score(model, reference_rankings(data)).median,
        "regret_bound_mean": float(bounds.mean()) if len(bounds) else None,
        "regret_bound_lost_share": float((bounds >= LOST_COST).mean()) if len(bounds) else None,
        "regret_variants": len(bounds),
    }


def _fig13(data, samples: int, splits: int, pair_weights: str) -> dict[str, Any] | None:
    """Median tau_w (soft voting, no preference weights) at the full data set over ``splits``
    random 2:1 splits (:func:`mentalsim.app.reproduction.fig13_rows`)."""
    from mentalsim.app.reproduction import fig13_rows

    if not splits:
        return None
    size = sum(1 for s in data.scenes if s.sequences)
    rows = [
        r
        for r in fig13_rows(data, size, samples, splits, _FIG13_SEED, pair_weights=pair_weights)
        if r["voting"] == "soft" and not r["weights"] and r["tau_w"] is not None
    ]
    values = [r["tau_w"] for r in rows]
    regrets = [r["regret"] for r in rows if r["regret"] is not None]
    return {
        "scenes": size,
        "splits": len(values),
        "tau_w_median": float(np.median(values)) if values else None,
        "tau_w_per_split": values,
        "regret_bound_mean": float(np.mean(regrets)) if regrets else None,
    }


def fit(
    datasets: list[dict[str, Any]],
    *,
    pair_weights: str | None = None,
    encoding: str | None = None,
    base: str | None = None,
    model_out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The deployment model: one RPC fit (:func:`mentalsim.factory.training.fit_ranker`, scored by
    cross-validation grouped by base scene) on **every** scene of ``datasets`` and every
    sample they hold, their test scenes included.

    The self-supervised loop (Algorithm 4) holds a third of its scenes out to judge each batch;
    once the loop is over, those scenes are data too. Executed damage falls steadily with the
    scenes trained on (``docs/trainer.md``), so a shipped champion is this fit, not the loop's
    last champion. The data sets must be of one object set; their scenes are kept apart in
    the folds even where two files number them alike. ``pair_weights`` and ``encoding``
    default to today's (``training.DEFAULT_PAIR_WEIGHTS``, ``features.DEFAULT_ENCODING``),
    ``base`` to ``training.DEFAULT_DEPLOYMENT_BASE`` (boosted trees).
    """
    from mentalsim.factory.training import fit_ranker

    pair_weights, encoding, base = _fit_options(datasets, pair_weights, encoding, base)
    started = time.perf_counter()
    merged = _merged_data(datasets, encoding, progress)
    loaded = time.perf_counter()
    model = fit_ranker(merged, pair_weights, base)
    fitted = time.perf_counter()
    if model_out is not None:
        model.save(model_out)
    trained = [s for s in merged.scenes if s.sequences]
    return {
        "campaigns": [d["campaign"]["name"] for d in datasets],
        "scenario": datasets[0]["campaign"]["scenario"],
        "object_set": list(datasets[0]["campaign"]["object_set"]),
        "policy": {"pair_weights": pair_weights, "feature_encoding": encoding, "base": base},
        "training_scenes": len(trained),
        "variants": sum(len(s.features) for s in trained),
        "samples": sum(len(q) for s in trained for q in s.sequences),
        "C": getattr(model, "C_", None),
        "cv_tau_w_median": float(
            np.max(model.scores_.mean(axis=0))
            if base == "logistic"
            else np.mean(model.cross_validation_["scores"])
        ),
        "seconds": {"load": round(loaded - started, 3), "fit": round(fitted - loaded, 3)},
    }


def _fit_options(datasets, pair_weights, encoding, base) -> tuple[str, str, str]:
    """:func:`fit`'s pair weights, feature encoding and base, each None replaced by today's
    default; a :class:`DatasetError` unless ``datasets`` are one or more of one object set."""
    from mentalsim.factory.training import BASES, DEFAULT_DEPLOYMENT_BASE, Policy, PolicyError
    from mentalsim.features import DEFAULT_ENCODING, check_encoding

    if not datasets:
        raise DatasetError("fitting needs at least one data set")
    keys = {tuple(sorted(d["campaign"]["object_set"])) for d in datasets}
    if len(keys) > 1:
        raise DatasetError(
            "the data sets are of different object sets: "
            + "; ".join(",".join(k) for k in sorted(keys))
        )
    pair_weights = Policy.named(pair_weights=pair_weights).pair_weights
    encoding = check_encoding(encoding or DEFAULT_ENCODING)
    base = base or DEFAULT_DEPLOYMENT_BASE
    if base not in BASES:
        raise PolicyError(f"base must be {' or '.join(BASES)}, got {base!r}")
    return pair_weights, encoding, base


def _merged_data(datasets, encoding: str, progress: bool):
    """Every sample of ``datasets`` as one campaign's (features in ``encoding``), every scene a
    training scene, the scenes of each data set numbered after those of the one before."""
    from dataclasses import replace

    from mentalsim.factory.training import CampaignData

    merged: CampaignData | None = None
    offset = 0
    with tempfile.TemporaryDirectory(prefix="mentalsim-fit-") as directory:
        for number, dataset in enumerate(datasets):  # a database each: one name may recur
            data = _campaign_data(dataset, encoding, Path(directory) / f"{number}.db", progress)
            scenes = [replace(s, index=offset + s.index, split="train") for s in data.scenes]
            offset += 1 + max((s["index"] for s in dataset["scenes"]), default=0)
            if merged is None:
                merged = replace(data, scenes=scenes)
            elif data.feature_names != merged.feature_names:
                raise DatasetError("the data sets' variants have different features")
            else:
                merged.scenes += scenes
    return merged


def _campaign_data(dataset, encoding: str, path: Path, progress: bool):
    """Every sample of ``dataset`` (features in ``encoding``), loaded through a database at
    ``path`` as the trainer loads a campaign (``training.load_campaign_data``)."""
    from mentalsim.factory.storage import make_engine, make_sessions, migrate
    from mentalsim.factory.training import load_campaign_data

    url = f"sqlite:///{path}"
    migrate(url, shipped_champions=False)
    engine = make_engine(url)
    try:
        sessions = make_sessions(engine)
        params = dict(dataset["campaign"]["params"]) | {"feature_encoding": encoding}
        campaign_id = load_dataset(sessions, dataset, params, progress=progress)
        with sessions() as session:
            return load_campaign_data(
                session, campaign_id, up_to_batch=10**9, include_rejected=True
            )
    finally:
        engine.dispose()
