"""Repeated planning of one scene with injected noise (Sections 4.5, 6.2.3).

R plans of the same scene, each with its own noise drawn from ``SeedSequence([seed, r])`` so the
result does not depend on how repetitions are spread over processes. The first-ranked sequences
give a histogram (Figs. 11-12, centre) and the pairwise preference weights w_ij (Eq. 4.5).
A repetition whose noisy world does not settle inside the workspace (an object rolls off) is a
failed repetition, listed in ``Repetitions.unsettled``, not a failed scene. Repetitions run in
forked processes: pybullet holds the GIL while stepping, so threads would not help
(``docs/facts.md#threads-do-not-parallelise-stepping``); forking (not spawning) keeps the API
usable from a plain script without a ``__main__`` guard.
"""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np
from tqdm import tqdm

from mentalsim.clustering import plan_scene
from mentalsim.cost import DEFAULT_WEIGHTS
from mentalsim.errors import SceneError
from mentalsim.metrics import preference_weights
from mentalsim.noise import NOISELESS, Noise
from mentalsim.planner import PlanResult
from mentalsim.scene import Scene


@dataclass
class Repetitions:
    """R plans of one scene and what they agree on."""

    labels: list[str]  # the scene's objects in canonical label order
    plans: list[PlanResult]
    numbers: list[int]  # the repetition number of each plan
    unsettled: list[int]  # repetitions whose noisy world did not settle: failed repetitions

    @property
    def sequences(self) -> list[list[str]]:
        return [p.sequence for p in self.plans if p.sequence is not None]

    def frequencies(self) -> list[tuple[list[str], int]]:
        """First-ranked sequences with their counts, most frequent first (ties: first seen)."""
        counts = Counter(tuple(s) for s in self.sequences)
        return [(list(s), c) for s, c in counts.most_common()]

    def weights(self) -> np.ndarray:
        """Preference weights w_ij (Eq. 4.5): the share of plans removing label i before j."""
        index = {label: i for i, label in enumerate(self.labels)}
        orders = [[index[o] for o in s] for s in self.sequences]
        if not orders:
            return np.full((len(self.labels), len(self.labels)), np.nan)
        return preference_weights(orders, len(self.labels))

    def to_dict(self) -> dict:
        w = self.weights()
        return {
            "labels": self.labels,
            "repetitions": len(self.plans) + len(self.unsettled),
            "unsettled": self.unsettled,
            "feasible": len(self.sequences),
            "frequencies": [{"sequence": s, "count": c} for s, c in self.frequencies()],
            "preference_weights": [[None if np.isnan(v) else float(v) for v in row] for row in w],
            "plans": [p.to_dict() for p in self.plans],
        }


def _plan_one(job) -> PlanResult | None:
    """One repetition; None if its noisy world does not settle (a failed repetition)."""
    scene, seed, repetition, noise, weights, exhaustive = job
    entropy = seed if isinstance(seed, tuple) else (seed,)
    rng = np.random.default_rng(np.random.SeedSequence([*entropy, repetition]))
    try:
        return plan_scene(scene, rng=rng, noise=noise, weights=weights, exhaustive=exhaustive)
    except SceneError:
        if noise == NOISELESS:
            raise  # the scene as given is not stable: the caller's error
        return None


def default_processes() -> int:
    """One process per available core."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def plan_repetitions(
    scene: Scene,
    repetitions: int,
    *,
    seed: int | tuple[int, ...] = 0,
    noise: Noise | None = None,
    weights=DEFAULT_WEIGHTS,
    exhaustive: bool = False,
    processes: int | None = None,
    progress: bool = False,
) -> Repetitions:
    """Plan ``scene`` ``repetitions`` times with independent noise, on ``processes`` cores.

    Repetition r draws from ``SeedSequence([*seed, r])`` (``seed`` an int or a tuple of ints).
    """
    if repetitions < 1:
        raise ValueError("repetitions must be at least 1")
    noise = Noise() if noise is None else noise
    jobs = [(scene, seed, r, noise, weights, exhaustive) for r in range(repetitions)]
    processes = min(processes or default_processes(), repetitions)
    bar = tqdm(total=repetitions, desc="planning", unit="plan", disable=not progress, leave=False)
    with bar:
        if processes == 1:
            plans = []
            for job in jobs:
                plans.append(_plan_one(job))
                bar.update()
        else:
            context = get_context("fork")  # no pybullet client exists in this process
            with ProcessPoolExecutor(processes, mp_context=context) as pool:
                plans = []
                for result in pool.map(_plan_one, jobs):
                    plans.append(result)
                    bar.update()
    if all(p is None for p in plans):
        raise SceneError(
            f"the scene is not stable under noise: in none of {repetitions} repetitions did it "
            "settle inside the workspace"
        )
    return Repetitions(
        labels=scene.ids,
        plans=[p for p in plans if p is not None],
        numbers=[r for r, p in enumerate(plans) if p is not None],
        unsettled=[r for r, p in enumerate(plans) if p is None],
    )
