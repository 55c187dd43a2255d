"""``mentalsim bench trainer``: one retrain + evaluation at the paper's size (Section 6.2.6:
80 scenes x 5 variants x 100 repetitions = 40000 samples).

Planning 40000 samples takes hours, so the benchmark writes **synthetic rows** into a fresh
SQLite database, shaped like the factory's: four labels (the logistics object set), 194
features per variant (23n + 17p for n = 4) drawn at random but deterministically from the
seed, and sequences from a noisy rule: label scores are a fixed random linear function of the
features, and each repetition removes the labels in the order of their scores plus Gumbel
noise (a Plackett-Luce draw), so repetitions disagree as real plans do. The timed part is
exactly what the trainer does after a batch: :func:`mentalsim.factory.training.retrain` (load from
the database, fit RPC, evaluate the new model and the champion on the test scenes, record).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import insert
from sqlalchemy.orm import sessionmaker

from mentalsim.factory.campaigns import batch_count, batch_range
from mentalsim.factory.jobs import CampaignSpec, get_or_create_campaign
from mentalsim.factory.storage import (
    Features,
    Job,
    JobStatus,
    Sample,
    Scene,
    Variant,
    make_engine,
    make_sessions,
)
from mentalsim.factory.training import scene_split

LABELS = ("dhl_box_0", "dhl_box_1", "detergent_bottle", "barrel")
OBJECT_SET = ["barrel", "detergent_bottle", "dhl_box", "dhl_box"]
_N_FEATURES = 23 * 4 + 17 * 6
_OBJECT_FEATURES = 23  # features per object come first (Table 1)
_INFORMATIVE = 3  # of them the rule uses; the other 182 features are noise to the rule
_VARIANT_NOISE = 0.05  # spread of a variant's features around its base scene's
_RULE_STREAM = 77  # the rule's random stream, apart from the scenes'


def synthetic_campaign(
    sessions: sessionmaker,
    name: str,
    *,
    scenes: int,
    variants: int,
    repetitions: int,
    seed: int = 0,
    initial: int = 10,
    batch: int = 5,
    noise: float = 0.5,
    n_features: int = _N_FEATURES,
    rejected_samples: str | None = None,
) -> int:
    """Store a trained campaign of ``scenes`` planned synthetic scenes (all jobs done); returns
    its id. ``noise`` is the Gumbel scale of the rule: 0 = every repetition agrees; fewer
    ``n_features`` than Table 1's 194 make the rule learnable from a handful of scenes;
    ``rejected_samples`` the campaign's policy (None: the default)."""
    spec = CampaignSpec(
        name=name, scenario="logistics", object_set=OBJECT_SET, variants=variants,
        repetitions=repetitions, seed=seed, initial=initial, batch=batch, max_scenes=scenes,
        rejected_samples=rejected_samples,
    )  # fmt: skip
    rule = np.random.default_rng(np.random.SeedSequence([seed, _RULE_STREAM]))
    per_object = min(_OBJECT_FEATURES, n_features // len(LABELS))
    informative = min(_INFORMATIVE, per_object)
    weights = np.zeros((len(LABELS), n_features))  # label j's score: its object's features
    for j in range(len(LABELS)):
        weights[j, j * per_object : j * per_object + informative] = rule.normal(size=informative)
    names = [f"f{k}" for k in range(n_features)]
    with sessions.begin() as session:
        campaign = get_or_create_campaign(session, spec)
        number = batch_count(campaign.params)
        batches = {i: b for b in range(number) for i in batch_range(campaign.params, b)}
        features, samples = [], []
        for index in range(scenes):
            rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
            scene = Scene(
                campaign_id=campaign.id, index=index, split=scene_split(seed, index),
                batch=batches[index],
            )  # fmt: skip
            session.add(scene)
            session.flush()
            base = rng.normal(size=n_features)
            for v in range(variants):
                variant = Variant(scene_id=scene.id, variant=v, scene_json={"synthetic": True})
                session.add(variant)
                session.flush()
                job = Job(variant_id=variant.id, campaign_id=campaign.id, status=JobStatus.DONE)
                session.add(job)
                session.flush()
                x = base + _VARIANT_NOISE * rng.normal(size=n_features)
                features.append(
                    {"variant_id": variant.id, "labels": list(LABELS), "names": names,
                     "values": x.tolist()}
                )  # fmt: skip
                scores = weights @ x + noise * rng.gumbel(size=(repetitions, len(LABELS)))
                for r, order in enumerate(np.argsort(-scores, axis=1)):
                    samples.append(_sample(variant.id, job.id, r, [LABELS[k] for k in order]))
        session.execute(insert(Features), features)
        session.execute(insert(Sample), samples)
    return campaign.id


def _sample(variant_id: int, job_id: int, repetition: int, sequence: list[str]) -> dict:
    return {
        "variant_id": variant_id, "job_id": job_id, "repetition": repetition,
        "sequence": sequence, "cost": 1.0, "node_costs": [0.25] * len(sequence),
        "second_cost": None, "second_node_costs": [], "pruned": {}, "total_nodes": 0,
        "simulated_nodes": 0, "significant_nodes": 0, "relaxed": False, "seconds": 0.0,
        "rejected": False,
    }  # fmt: skip


def run_benchmark(
    *, scenes: int = 80, variants: int = 5, repetitions: int = 100, seed: int = 0
) -> dict[str, Any]:
    """Time one retrain + evaluation (with a champion to compare against) on synthetic rows."""
    from mentalsim.factory.storage import migrate
    from mentalsim.factory.training import (
        fit_ranker,
        load_campaign_data,
        reference_rankings,
        retrain,
        score,
    )

    with tempfile.TemporaryDirectory(prefix="mentalsim-bench-") as directory:
        url = f"sqlite:///{Path(directory) / 'bench.db'}"
        migrate(url, shipped_champions=False)
        engine = make_engine(url)
        sessions = make_sessions(engine)
        start = time.perf_counter()
        campaign_id = synthetic_campaign(
            sessions, "bench", scenes=scenes, variants=variants, repetitions=repetitions,
            seed=seed, initial=max(3, scenes - 5), batch=5,
        )  # fmt: skip
        stored = time.perf_counter() - start
        last = 1 if scenes > 3 else 0
        if last:
            retrain(sessions, campaign_id, 0)  # the champion the timed run is compared with
        with sessions() as session:  # the steps of retrain, timed one by one (nothing stored)
            t0 = time.perf_counter()
            data = load_campaign_data(session, campaign_id, up_to_batch=last)
            t1 = time.perf_counter()
            model = fit_ranker(data)
            t2 = time.perf_counter()
            result = score(model, reference_rankings(data))
            t3 = time.perf_counter()
        start = time.perf_counter()
        outcome = retrain(sessions, campaign_id, last)
        total = time.perf_counter() - start
        engine.dispose()
    return {
        "scenes": scenes,
        "variants": variants,
        "repetitions": repetitions,
        "samples": scenes * variants * repetitions,
        "training_scenes": len(data.split("train")),
        "test_scenes": len(data.split("test")),
        "retrain_and_evaluate_seconds": round(total, 3),
        "load_seconds": round(t1 - t0, 3),
        "fit_seconds": round(t2 - t1, 3),
        "evaluate_seconds": round(t3 - t2, 3),
        "tau_w_median": round(result.median, 3),
        "tau_w_q1": round(result.q1, 3),
        "tau_w_q3": round(result.q3, 3),
        "promoted": outcome.promoted,
        "store_synthetic_rows_seconds": round(stored, 3),
        "target_seconds": 3.0,
    }
