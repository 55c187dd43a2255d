"""``mentalsim bench simulate``: latency of ``POST /v1/simulate`` of a 4-object order, one core.

The API runs as its own uvicorn process (one worker, pinned to one core) on a private SQLite
database, and one real HTTP client posts generated 4-object scenes of both scenarios (seeded)
with a random order each, in turn: once without and once with ``trajectories``. Reported: the
latency percentiles of each and the size of the answers with trajectories (issue 17's target:
p50 <= 0.3 s, and a 4-object answer under 1 MB).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from mentalsim.app.benchmarks.api import _percentiles, api_server
from mentalsim.factory.storage import migrate
from mentalsim.generation import generate_scenes
from mentalsim.scenarios import BUILTIN_SCENARIOS

_SCENES = 6  # per scenario


def _bodies(seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    bodies = []
    for name in BUILTIN_SCENARIOS:
        for group in generate_scenes(BUILTIN_SCENARIOS[name], _SCENES, seed=seed, variants=1):
            scene = group[0]
            order = [scene.ids[i] for i in rng.permutation(len(scene.ids))]
            bodies.append({"scene": scene.to_dict(), "order": order, "seed": 0})
    return bodies


def run_benchmark(*, requests: int = 60, seed: int = 0) -> dict:
    bodies = _bodies(seed)
    with tempfile.TemporaryDirectory(prefix="mentalsim-simulate-bench-") as tmp:
        database = f"sqlite:///{Path(tmp) / 'api.db'}"
        migrate(database)
        results: dict[str, list] = {"plain": [], "trajectories": []}
        sizes, errors = [], 0
        core = {min(os.sched_getaffinity(0))}
        with (
            api_server(database, Path(tmp) / "var", cores=core) as url,
            httpx.Client(base_url=url, timeout=120) as client,
        ):
            for body in bodies[:2]:  # warm-up: pybullet clients, imports
                client.post("/v1/simulate", json=body)
            for k in range(requests):
                for kind in results:
                    body = dict(bodies[k % len(bodies)], trajectories=kind == "trajectories")
                    start = time.perf_counter()
                    response = client.post("/v1/simulate", json=body)
                    results[kind].append(time.perf_counter() - start)
                    errors += response.status_code != 200
                    if kind == "trajectories":
                        sizes.append(len(response.content))
    return {
        "objects": 4, "cores": 1, "errors": errors,
        "plain": _percentiles(results["plain"]),
        "trajectories": _percentiles(results["trajectories"]),
        "answer_kb": {"mean": float(np.mean(sizes)) / 1e3, "max": float(np.max(sizes)) / 1e3},
    }  # fmt: skip


def summary(result: dict) -> str:
    plain, traj = result["plain"], result["trajectories"]
    return (
        f"POST /v1/simulate, 4 objects, 1 core: p50 {plain['p50_ms']:.0f} ms, p99 "
        f"{plain['p99_ms']:.0f} ms; with trajectories p50 {traj['p50_ms']:.0f} ms, answers "
        f"{result['answer_kb']['mean']:.0f} kB mean, {result['answer_kb']['max']:.0f} kB max; "
        f"{result['errors']} errors\n" + json.dumps(result)
    )
