"""What if the robot took them in *this* order? One order carried out in physics (issue 17).

:func:`simulate` resolves an order (the objects by name, ``"planner"``, ``"model"`` or a name
of :data:`mentalsim.damage.BASELINES`) and carries it out once with
:func:`mentalsim.damage.execute` under the noise draw of ``seed``: the numbers are those of
``execute(scene, order, rng=np.random.default_rng(seed))``. ``POST /v1/simulate`` and
``mentalsim simulate`` answer with it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass

import numpy as np

from mentalsim.damage import BASELINES, Execution, execute
from mentalsim.errors import MentalsimError
from mentalsim.robust import DEFAULT_BUDGET, Stop
from mentalsim.scene import Scene
from mentalsim.sequencing import decide

STRATEGIES = ("planner", "model", *BASELINES)
#: Frames per simulated second of a replay: a 4-object answer stays well under 1 MB.
REPLAY_FPS = 30.0


@dataclass
class WhatIf:
    """An order, how it was chosen, and what carrying it out once did."""

    order: list[str]  # the order asked for (resolved)
    strategy: str  # "given", "planner", "model" or a baseline's name
    seed: int
    execution: Execution
    seconds: float

    def to_dict(self, *, trajectories: bool = False) -> dict:
        run = self.execution
        steps = [asdict(s) for s in run.steps]
        if not trajectories:
            for step in steps:
                del step["frames"]
        answer = {
            "order": self.order,
            "strategy": self.strategy,
            "seed": self.seed,
            "sequence": run.sequence,
            "node_costs": run.node_costs,
            "cost": run.cost,
            "lost": run.lost,
            "failures": run.failures,
            "damage": run.damage,
            "steps": steps,
            "seconds": self.seconds,
        }
        if trajectories:
            answer["replay"] = {"fps": REPLAY_FPS, "start": run.start_poses}
        return answer


def resolve(
    scene: Scene,
    order: list[str] | str,
    *,
    seed: int = 0,
    champions=None,
    time_budget: float = DEFAULT_BUDGET,
    admit: Callable[[float], AbstractContextManager] | None = None,
    executor=None,
    stop: Stop | None = None,
) -> tuple[list[str], str]:
    """The order to carry out and its strategy: ``order`` itself, or the one a strategy picks.

    Raises
    ------
    MentalsimError
        If ``order`` names an unknown strategy, or is not an order of the scene's objects.
    mentalsim.sequencing.NoModelError
        If ``order`` is ``"model"`` and the object set has no champion.
    """
    if isinstance(order, str):
        if order not in STRATEGIES:
            raise MentalsimError(
                f"order must be a list of the scene's objects or one of {', '.join(STRATEGIES)}"
                f", got {order!r}"
            )
        if order in BASELINES:
            return BASELINES[order](scene, np.random.default_rng([seed, 1])), order
        mode = "plan" if order == "planner" else "model"
        decision = decide(
            scene, mode=mode, champions=champions or (lambda key: None), time_budget=time_budget,
            seed=seed, admit=admit, executor=executor, stop=stop,
        )  # fmt: skip
        return decision.sequence, order
    unknown = [i for i in order if i not in scene.ids]
    missing = [i for i in scene.ids if i not in order]
    repeated = sorted({i for i in order if order.count(i) > 1})
    if unknown or missing or repeated:
        problems = [f"unknown {', '.join(map(repr, unknown))}"] if unknown else []
        problems += [f"missing {', '.join(map(repr, missing))}"] if missing else []
        problems += [f"repeated {', '.join(map(repr, repeated))}"] if repeated else []
        raise MentalsimError(
            f"order must name each of the scene's objects once ({', '.join(scene.ids)}): "
            + "; ".join(problems)
        )
    return list(order), "given"


def simulate(
    scene: Scene,
    order: list[str] | str,
    *,
    seed: int = 0,
    trajectories: bool = False,
    champions=None,
    time_budget: float = DEFAULT_BUDGET,
    admit: Callable[[float], AbstractContextManager] | None = None,
    executor=None,
    stop: Stop | None = None,
) -> WhatIf:
    """Carry out ``order`` (see :func:`resolve`) once under the noise draw of ``seed``.

    ``time_budget`` bounds the planning of ``"planner"`` (and a model's verification); carrying
    the order out is one execution, not cut short. ``champions`` serves ``"model"``
    (:func:`mentalsim.sequencing.decide`); ``admit`` takes a planning slot; ``stop`` abandons
    the planning (:class:`mentalsim.robust.Stop`).
    """
    start = time.perf_counter()
    resolved, strategy = resolve(
        scene, order, seed=seed, champions=champions, time_budget=time_budget, admit=admit,
        executor=executor, stop=stop,
    )  # fmt: skip
    run = execute(
        scene, resolved, rng=np.random.default_rng(seed),
        replay_fps=REPLAY_FPS if trajectories else None,
    )  # fmt: skip
    return WhatIf(resolved, strategy, seed, run, time.perf_counter() - start)
