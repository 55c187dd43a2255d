"""``mentalsim bench ranking``: RPC against a plain scikit-learn RPC on the label-ranking
benchmark data sets (10-fold cross-validation), and RPC's speed on data the size of the
paper's training set (Section 6.2.6: 80 scenes x 5 variants x 100 repetitions = 40,000 samples,
194 features, 4 labels).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import KFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tqdm import tqdm

from mentalsim.errors import RankingInputError
from mentalsim.label_ranking_data import LabelRankingData, load_label_ranking
from mentalsim.metrics import kendall_tau
from mentalsim.ranking import RPCRanker

DATA_ENV = "MENTALSIM_LABEL_RANKING_DATA"
_FOLDS = 10
_SEED = 0
_C = 1.0
_SPEED_FITS = 5  # median of this many fits
_PREDICT_CALLS = 1000


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print a Markdown table (or JSON with ``--json``) on stdout."""
    directory = find_data_dir(args.data)
    paths = sorted(directory.glob("*.csv"))
    if not paths:
        raise RankingInputError(f"no *.csv label-ranking files in {directory}")
    datasets = [load_label_ranking(path) for path in paths]
    speed_steps = 0 if args.no_speed else 2 * _SPEED_FITS + 2
    with tqdm(
        total=len(datasets) * _FOLDS + speed_steps,
        desc="bench ranking",
        unit="fit",
        file=sys.stderr,
        disable=None,
    ) as progress:
        report: dict[str, Any] = {
            "folds": _FOLDS,
            "seed": _SEED,
            "C": _C,
            "datasets": [cross_validate(data, progress) for data in datasets],
        }
        if not args.no_speed:
            report["speed"] = measure_speed(progress)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def find_data_dir(given: Path | None) -> Path:
    """``given``, else ``$MENTALSIM_LABEL_RANKING_DATA``: the user's directory of the benchmark
    data sets (``docs/references.md#label-ranking-benchmark-data``)."""
    if given is None and os.environ.get(DATA_ENV):
        given = Path(os.environ[DATA_ENV])
    if given is None:
        raise RankingInputError(
            f"no label-ranking data directory: pass --data DIR or set {DATA_ENV} "
            "(the data sets: docs/references.md)"
        )
    if not given.is_dir():
        raise RankingInputError(f"label-ranking data directory {given} does not exist")
    return given


class PlainRPC:
    """The reference: one scikit-learn ``StandardScaler + LogisticRegression(C)`` per label
    pair (a pair that never varies predicts its outcome), votes = summed probabilities."""

    def __init__(self, *, C: float) -> None:
        self.C = C

    def fit(self, X: np.ndarray, Y: np.ndarray) -> PlainRPC:
        self.n_labels_ = Y.shape[1]
        self.models_: list[Any] = []
        for i, j in zip(*np.triu_indices(self.n_labels_, k=1), strict=True):
            before = Y[:, i] < Y[:, j]
            if before.all() or not before.any():
                self.models_.append(float(before[0]))
            else:
                model = make_pipeline(StandardScaler(), LogisticRegression(C=self.C, max_iter=1000))
                self.models_.append(model.fit(X, before))
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        scores = np.zeros((len(X), self.n_labels_))
        pairs = zip(*np.triu_indices(self.n_labels_, k=1), strict=True)
        for (i, j), model in zip(pairs, self.models_, strict=True):
            p = model if isinstance(model, float) else model.predict_proba(X)[:, 1]
            scores[:, i] += p
            scores[:, j] += 1.0 - p
        return np.argsort(np.argsort(-scores, axis=1, kind="stable"), axis=1) + 1


def cross_validate(data: LabelRankingData, progress: tqdm) -> dict[str, Any]:
    """Mean Kendall's tau over 10 shuffled folds (seed 0) and mean fit time per fold."""
    progress.set_postfix_str(data.name)
    taus: dict[str, list[float]] = {"soft": [], "binary": [], "reference": []}
    seconds: dict[str, list[float]] = {"rpc": [], "reference": []}
    folds = KFold(n_splits=_FOLDS, shuffle=True, random_state=_SEED).split(data.X)
    for train, test in folds:
        start = time.perf_counter()
        model = RPCRanker(C=_C).fit(data.X[train], data.Y[train])
        seconds["rpc"].append(time.perf_counter() - start)
        for voting in ("soft", "binary"):
            taus[voting].append(model.set_params(voting=voting).score(data.X[test], data.Y[test]))
        start = time.perf_counter()
        reference = PlainRPC(C=_C).fit(data.X[train], data.Y[train])
        seconds["reference"].append(time.perf_counter() - start)
        tau = kendall_tau(reference.predict(data.X[test]), data.Y[test])
        taus["reference"].append(float(np.mean(tau)))
        progress.update()
    return {
        "name": data.name,
        "n_samples": int(data.X.shape[0]),
        "n_features": int(data.X.shape[1]),
        "n_labels": int(data.Y.shape[1]),
        **{f"tau_{key}": float(np.mean(values)) for key, values in taus.items()},
        "fit_seconds": float(np.mean(seconds["rpc"])),
        "fit_seconds_reference": float(np.mean(seconds["reference"])),
    }


def make_repeated_scenes(
    *, n_scenes: int, repetitions: int, n_features: int, n_labels: int, random_state: int
) -> tuple[np.ndarray, np.ndarray]:
    """Planner-like data: each scene's features repeated ``repetitions`` times, each time with
    the ranking of noisy linear label utilities (Gumbel noise), like R noisy planning runs.

    Returns
    -------
    X : ndarray of shape (n_scenes * repetitions, n_features)
    Y : ndarray of int64 of shape (n_scenes * repetitions, n_labels)
    """
    rng = np.random.default_rng(random_state)
    scenes = rng.normal(size=(n_scenes, n_features))
    effect = rng.normal(size=(n_features, n_labels)) * 2.0 / np.sqrt(n_features)
    utility = np.repeat(scenes @ effect, repetitions, axis=0)
    utility += rng.gumbel(size=utility.shape)
    Y = np.argsort(np.argsort(-utility, axis=1), axis=1) + 1
    return np.repeat(scenes, repetitions, axis=0), Y


def measure_speed(
    progress: tqdm,
    *,
    n_scenes: int = 400,
    repetitions: int = 100,
    n_features: int = 194,
    n_labels: int = 4,
) -> dict[str, Any]:
    """RPC fit time on synthetic data of the paper's size (Section 6.2.6) with repeated scenes,
    and with every row distinct; the reference's fit time; the latency of predicting one
    sample."""
    progress.set_postfix_str("speed")
    n_samples = n_scenes * repetitions
    shape = {"n_features": n_features, "n_labels": n_labels, "random_state": _SEED}
    repeated = make_repeated_scenes(n_scenes=n_scenes, repetitions=repetitions, **shape)
    distinct = make_repeated_scenes(n_scenes=n_samples, repetitions=1, **shape)

    def median_fit_seconds(X: np.ndarray, Y: np.ndarray) -> tuple[float, RPCRanker]:
        times = []
        for _ in range(_SPEED_FITS):
            start = time.perf_counter()
            model = RPCRanker(C=_C).fit(X, Y)
            times.append(time.perf_counter() - start)
            progress.update()
        return statistics.median(times), model

    fit_repeated, model = median_fit_seconds(*repeated)
    fit_distinct, _ = median_fit_seconds(*distinct)
    start = time.perf_counter()
    PlainRPC(C=_C).fit(*repeated)
    fit_reference = time.perf_counter() - start
    progress.update()

    scenes = repeated[0][::repetitions]
    latencies = []
    for call in range(_PREDICT_CALLS):
        sample = scenes[call % len(scenes)][None, :]
        start = time.perf_counter()
        model.predict(sample)
        latencies.append(time.perf_counter() - start)
    progress.update()
    return {
        "n_samples": n_samples,
        "n_features": n_features,
        "n_labels": n_labels,
        "n_scenes": n_scenes,
        "repetitions": repetitions,
        "fit_seconds": fit_repeated,
        "fit_seconds_all_rows_distinct": fit_distinct,
        "fit_seconds_reference": fit_reference,
        "predict_one_ms_median": 1e3 * statistics.median(latencies),
        "predict_one_ms_p99": 1e3 * float(np.percentile(latencies, 99)),
    }


def format_report(report: dict[str, Any]) -> str:
    """The report as Markdown tables."""
    lines = [
        f"{report['folds']}-fold CV (shuffled, seed {report['seed']}), C = {report['C']}, "
        "mean Kendall's tau; fit = mean seconds per fold",
        "",
        "| data set | samples | features | labels | tau soft | tau binary | tau reference "
        "| soft - ref | fit s | fit s reference |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in report["datasets"]:
        lines.append(
            f"| {row['name']} | {row['n_samples']} | {row['n_features']} | {row['n_labels']} "
            f"| {row['tau_soft']:.4f} | {row['tau_binary']:.4f} | {row['tau_reference']:.4f} "
            f"| {row['tau_soft'] - row['tau_reference']:+.4f} | {row['fit_seconds']:.3f} "
            f"| {row['fit_seconds_reference']:.3f} |"
        )
    speed = report.get("speed")
    if speed is None:
        return "\n".join(lines)
    lines += [
        "",
        f"Speed: {speed['n_samples']} samples x {speed['n_features']} features, "
        f"{speed['n_labels']} labels",
        "",
        "| measure | value |",
        "|---|---:|",
        f"| RPC fit, {speed['n_scenes']} scenes x {speed['repetitions']} repetitions "
        f"| {speed['fit_seconds']:.3f} s |",
        f"| RPC fit, all rows distinct | {speed['fit_seconds_all_rows_distinct']:.3f} s |",
        f"| reference fit, {speed['n_scenes']} scenes x {speed['repetitions']} repetitions "
        f"| {speed['fit_seconds_reference']:.3f} s |",
        f"| predict one sample, median | {speed['predict_one_ms_median']:.3f} ms |",
        f"| predict one sample, 99th percentile | {speed['predict_one_ms_p99']:.3f} ms |",
    ]
    return "\n".join(lines)
