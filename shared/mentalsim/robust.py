"""Robust answers: the order with the least expected damage under perception noise (Sec. 6.2.3).

The nominal plan is the cheapest order for the scene exactly as perceived. A real robot meets a
scene that differs from its perception by a few millimetres, grasps that differ by its own
noise, and friction it does not know, and a nominal optimum can be brittle under them. The
paper plans each scene repeatedly under injected noise (Section 6.2.3); :func:`plan_robust`
uses those repetitions to answer:

1. **candidates**: the sequence and the runner-up of the nominal plan and of each noisy
   repetition, planned in parallel on the available cores for as long as a share
   (``PLANNING_SHARE``) of the time budget allows, and later whenever a single candidate is
   left standing; and the nearest-first and highest-first orders
   (:data:`mentalsim.damage.BASELINES`), so that the answer is not worse than those;
2. **scoring**: the candidates are carried out (:func:`mentalsim.damage.execute_many`, the very
   removal the planner simulates) under fresh draws, every candidate under the same draws
   (common random numbers), orders that begin alike sharing the simulation of their common
   beginning. A run scores its damage (:func:`mentalsim.cost.sequence_damage`: saturated node
   costs plus ``LOST_COST`` per lost object), and an object it could not remove counts as lost;
3. **racing**: draw after draw, every live candidate is carried out, and one whose damage
   exceeds the leader's draw by draw by more than two standard errors of the differences is
   dropped, until the budget ends or the race is decided (one candidate left with
   ``ENOUGH_RUNS`` runs, or every one left with ``MAX_RUNS``); when the time left cannot carry
   every candidate to three runs, only a field of them that it can is scored (``_field``);
4. **answer**: of the live candidates with at least three runs, the one with the lowest mean
   damage over the draws all of them saw, with its spread over its runs; with none, the
   nominal plan's sequence, and without one (the budget ended before the nominal search found
   a complete order) the nearest-first order.

The budget is a deadline: a plan queued behind other work in a shared pool only gets what is
left of it when it starts, and at the deadline the race stops waiting for plans and runs still
in progress (they stop at it too, or take one run's time). A :class:`Stop` ends it sooner: a
server sets it when its client disconnects, and plans in its pool's processes see it through
shared flags (:func:`install_stop_flags`) at their next node.

A draw whose world does not settle inside the workspace is a failed repetition (or run), not
a failed request. Repetition ``k`` draws from ``SeedSequence([seed, 1, k])``, fresh draw ``j``
from ``SeedSequence([seed, 2, j])``: the answer depends on the seed and on how many plans and
runs the budget allowed, not on the number of processes.
"""

from __future__ import annotations

import math
import os
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context

import numpy as np

from mentalsim.clustering import plan_scene
from mentalsim.cost import DEFAULT_WEIGHTS, LOST_COST
from mentalsim.damage import BASELINES, execute, execute_many
from mentalsim.errors import SceneError
from mentalsim.noise import NOISELESS, Noise, NoiseDraw
from mentalsim.planner import PlanResult, plan
from mentalsim.repetitions import default_processes
from mentalsim.scene import Scene

DEFAULT_BUDGET = 1.5  # seconds for a whole robust plan
PLANNING_SHARE = 0.45  # of the budget spent planning candidates; the rest scores them
_REPETITION_STREAM, _FRESH_STREAM = 1, 2
_BUDGET_MARGIN = 0.08  # share of the budget kept free: runs take longer than estimated
_MIN_RUNS_TO_DROP = 3  # runs a candidate and the leader need before one can be dropped
_MIN_RUNS_TO_ANSWER = 3  # runs a candidate needs to be the answer (else: the nominal plan's)
_BASELINE_CANDIDATES = ("nearest_first", "highest_first")
_BASELINE_SOURCES = tuple(name.replace("_", "-") for name in _BASELINE_CANDIDATES)
MAX_REPETITIONS = 20  # noisy plans proposing candidates, however long the budget
MAX_RUNS = 30  # runs per candidate, however long the budget
ENOUGH_RUNS = 8  # runs of the last candidate standing after which the race ends
_STOP_POLL = 0.1  # seconds between the race's looks at its Stop
_FLAGS = None  # in a pool's process: the server's shared stop flags (install_stop_flags)


def install_stop_flags(flags, niceness: int = 0) -> None:
    """Pool initializer: share a server's stop flags (a ``multiprocessing`` int64 ``Array``)
    with this process, so that its plans stop when a :class:`Stop` bound to one is set; and
    add ``niceness`` to its own, so that the server that started it keeps the CPU it needs."""
    global _FLAGS
    _FLAGS = flags
    if niceness:
        os.nice(niceness)


class Stop:
    """A request's stop signal (issue 16: planning stops when its client disconnects).

    :meth:`set` ends the race of :func:`plan_robust` within ``_STOP_POLL`` s. Bound to flag
    ``slot`` of a pool's shared flags (:meth:`bind`, while the request holds that planning
    slot), it also stops the request's plans running in the pool's processes at their next node:
    each reads the flag and stops once it no longer holds the request's ``generation``.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self._flags = None
        self.token: tuple[int, int] | None = None  # (slot, generation), sent with each plan

    def bind(self, flags, slot: int, generation: int) -> None:
        self._flags, self.token = flags, (slot, generation)
        flags[slot] = 0 if self._event.is_set() else generation

    def unbind(self) -> None:
        """Release the flag: plans of this request still running stop."""
        if self.token is not None:
            self._flags[self.token[0]] = 0
        self._flags = self.token = None

    def set(self) -> None:
        self._event.set()
        if self.token is not None:
            self._flags[self.token[0]] = 0

    def is_set(self) -> bool:
        return self._event.is_set()


def _stopper(token):
    """In a pool's process: whether the plan sent with ``token`` is to stop, or ``None``."""
    if token is None or _FLAGS is None:
        return None
    flags, (slot, generation) = _FLAGS, token
    return lambda: flags[slot] != generation


@dataclass
class Candidate:
    """One candidate order and how it fared when carried out."""

    sequence: list[str]
    sources: list[str]  # "nominal", "runner-up", "repetition k": where it was proposed
    runs: dict[int, tuple[float, int]] = field(default_factory=dict)  # draw -> (damage, lost)
    dropped: bool = False  # the race found it clearly worse than the leader
    in_flight: set[int] = field(default_factory=set)  # draws being carried out

    @property
    def damages(self) -> list[float]:
        return [damage for damage, _ in self.runs.values()]

    @property
    def mean(self) -> float:
        return float(np.mean(self.damages)) if self.runs else math.inf

    @property
    def std(self) -> float:
        return float(np.std(self.damages, ddof=1)) if len(self.runs) > 1 else 0.0

    @property
    def lost_per_run(self) -> float:
        return float(np.mean([lost for _, lost in self.runs.values()])) if self.runs else 0.0

    def to_dict(self) -> dict:
        return {
            "sequence": self.sequence,
            "sources": self.sources,
            "runs": len(self.runs),
            "expected_damage": self.mean if self.runs else None,
            "damage_std": self.std,
            "lost_per_run": self.lost_per_run if self.runs else None,
            "dropped": self.dropped,
        }


@dataclass
class RobustPlan:
    """The answer of :func:`plan_robust` and the evidence behind it."""

    sequence: list[str] | None  # None: no plan found a feasible order
    expected_damage: float  # mean damage of the answer over its runs (inf: never carried out)
    damage_std: float
    damage_range: tuple[float, float]  # lowest and highest damage of its runs
    lost_per_run: float  # objects lost (or not removable) per run of the answer
    runs: int  # runs of the answer
    nominal: PlanResult | None  # the noiseless plan (None if it found no order)
    repetitions: list[PlanResult | None]  # noisy plans; None: that draw did not settle
    candidates: list[Candidate]
    seconds: float
    final_poses: dict[str, list[float]] = field(default_factory=dict)  # extra passive objects
    complete: bool = True  # False: the budget ended the nominal search (or it never returned)
    source: str | None = None  # where the answer was proposed: "nominal", "nearest-first", ...

    def to_dict(self) -> dict:
        finite = math.isfinite(self.expected_damage)
        return {
            "sequence": self.sequence,
            "complete": self.complete,
            "source": self.source,
            "expected_damage": self.expected_damage if finite else None,
            "damage_std": self.damage_std,
            "damage_range": list(self.damage_range) if finite else None,
            "lost_per_run": self.lost_per_run,
            "runs": self.runs,
            "lost_cost": LOST_COST,
            "seconds": self.seconds,
            "nominal": self.nominal.to_dict() if self.nominal else None,
            "repetitions": len(self.repetitions),
            "failed_repetitions": sum(r is None for r in self.repetitions),
            "candidates": [c.to_dict() for c in self.candidates],
        }


def _plan_task(job) -> PlanResult | None:
    scene, draw, active, weights, deadline, token = job
    budget = max(deadline - time.time(), 0.0)  # wall clock: the deadline crosses processes
    options = dict(draw=draw, weights=weights, time_budget=budget, stop=_stopper(token))
    try:
        if active is None:
            return plan_scene(scene, **options)
        return plan(scene, active=active, **options)
    except SceneError:
        if draw.noise == NOISELESS:
            raise  # the scene as given does not settle: the caller's error
        return None  # this draw's world does not settle: a failed repetition


def _run_task(job) -> list[tuple[float, int]] | None:
    """Every order of the job carried out under one draw: (damage, lost) each, or None when
    the draw's world does not settle."""
    scene, sequences, draw, active, weights = job
    try:
        runs = execute_many(scene, sequences, draw=draw, weights=weights, active=active)
    except SceneError:
        return None
    return [
        (run.damage + LOST_COST * len(run.failures), len(run.lost) + len(run.failures))
        for run in runs
    ]


class _Inline(Executor):
    """Runs each task at once in this process (one core, or no process pool wanted)."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:  # noqa: BLE001 - handed to the caller by result()
            future.set_exception(error)
        return future


def plan_robust(
    scene: Scene,
    *,
    seed: int | tuple[int, ...] = 0,
    noise: Noise | None = None,
    weights=DEFAULT_WEIGHTS,
    time_budget: float = DEFAULT_BUDGET,
    active: list[str] | None = None,
    processes: int | None = None,
    executor: Executor | None = None,
    stop: Stop | None = None,
) -> RobustPlan:
    """The removal order of ``scene`` with the least expected damage under ``noise``.

    Parameters
    ----------
    seed : int or tuple of ints
        Seed of every draw of noise (see the module docstring).
    noise : Noise
        The noise a real robot meets (``Noise()`` by default).
    time_budget : float
        Seconds for the whole answer: no plan runs and no run is started past it (by its
        measured duration). With ``active``, where the answer leaves the other objects
        (``final_poses``) is the nominal plan's, or the answer carried out once more if that
        fits in the budget; else they keep their poses (empty ``final_poses``).
    active : list of str, optional
        Plan only these objects (a cluster); the others stay in the scene as passive objects.
    processes : int, optional
        Processes to plan and carry out in (default: one per core); ignored with ``executor``.
    executor : concurrent.futures.Executor, optional
        A pool to run in, kept by the caller (for example a server's).
    stop : Stop, optional
        Ends the race when set, as the end of the budget does (the answer is then what was
        found so far).
    """
    start = time.perf_counter()
    deadline = start + (1.0 - _BUDGET_MARGIN) * time_budget  # room for the last runs' spread
    noise = Noise() if noise is None else noise
    entropy = seed if isinstance(seed, tuple) else (seed,)
    own = None
    if executor is None:
        processes = processes or default_processes()
        if processes > 1:
            own = ProcessPoolExecutor(processes, mp_context=get_context("fork"))
            executor = own
        else:
            executor = _Inline()
    slots = getattr(executor, "_max_workers", 1)
    try:
        race = _Race(
            scene, entropy, noise, weights, active, executor, slots, start, deadline,
            start + time_budget, stop,
        )  # fmt: skip
        return race.run()
    finally:
        if own is not None:
            own.shutdown(wait=False, cancel_futures=True)


class _Race:
    """The scheduler of :func:`plan_robust`: fills free slots with plans, then with runs."""

    def __init__(
        self, scene, entropy, noise, weights, active, executor, slots, start, deadline, end, stop
    ):
        self.scene, self.entropy, self.noise, self.weights = scene, entropy, noise, weights
        self.active, self.executor, self.slots = active, executor, slots
        self.start, self.deadline, self.end, self.stop = start, deadline, end, stop
        self.token = None if stop is None else stop.token
        self.abandoned = False  # the race stopped waiting for tasks at the end of the budget
        self.plan_until = start + PLANNING_SHARE * (deadline - start)
        self.nominal: PlanResult | None = None
        self.repetitions: dict[int, PlanResult | None] = {}
        self.candidates: list[Candidate] = []
        self.draws = 0  # fresh draws begun
        self.bad_draws: set[int] = set()  # draws whose world does not settle
        self.plan_seconds: list[float] = []
        self.run_seconds: list[float] = []  # per order carried out
        self.pending: dict = {}  # future -> (kind, payload, submitted at)
        self.next_repetition = 0

    def draw(self, stream: int, k: int) -> NoiseDraw:
        rng = np.random.default_rng(np.random.SeedSequence([*self.entropy, stream, k]))
        return NoiseDraw.from_rng(rng, self.noise)

    def _submit(self, kind, fn, job, payload) -> None:
        self.pending[self.executor.submit(fn, job)] = (kind, payload, time.perf_counter())

    def _submit_plan(self, k: int | None) -> None:
        """Plan repetition ``k`` within the planning share, or (``None``) the nominal plan,
        which may take the whole budget."""
        until = self.deadline if k is None else self.plan_until
        deadline = time.time() + until - time.perf_counter()
        if k is None:
            draw = NoiseDraw(NOISELESS, self.entropy)
        else:
            draw = self.draw(_REPETITION_STREAM, k)
            self.next_repetition = k + 1
        job = (self.scene, draw, self.active, self.weights, deadline, self.token)
        self._submit("plan", _plan_task, job, k)

    def _estimate(self, seconds: list[float], default: float) -> float:
        """A cautious duration: the 90th percentile of those measured so far."""
        return float(np.percentile(seconds, 90)) if seconds else default

    def _field(self, alive: list[Candidate]) -> list[Candidate]:
        """The live candidates the time left can carry to the runs an answer needs
        (``_MIN_RUNS_TO_ANSWER``), each admitted while the runs still needed by it and by those
        before it fit in the slots until the deadline (with too many candidates for the time,
        scoring all of them once would leave none with enough runs). In order: those with
        runs, the nominal plan's, those proposed by more plans, the baselines last."""
        per_run = self._estimate(self.run_seconds, 0.07)
        room = (self.deadline - time.perf_counter()) * self.slots / per_run

        def rank(c: Candidate) -> tuple:
            baseline = any(s in _BASELINE_SOURCES for s in c.sources)
            has_runs = min(len(c.runs), _MIN_RUNS_TO_ANSWER)
            return (-has_runs, "nominal" not in c.sources, -len(c.sources), baseline)

        ranked = sorted(alive, key=rank)
        field, needed = [], 0
        for c in ranked:
            needed += max(_MIN_RUNS_TO_ANSWER - len(c.runs), 0)
            if needed > room and field:
                break
            field.append(c)
        return field

    def _next_runs(self) -> tuple[int, list[Candidate]] | None:
        """The draw to carry out next and its candidates: the earliest draw some live candidate
        still lacks (so that all are compared on the same draws), else a new one."""
        alive = self._field([c for c in self.candidates if not c.dropped])
        alive = [c for c in alive if len(c.runs) < MAX_RUNS]
        for j in range(self.draws):
            if j in self.bad_draws:
                continue
            lacking = [c for c in alive if j not in c.runs and j not in c.in_flight]
            if lacking:
                return j, lacking
        if not alive:
            return None
        self.draws += 1
        return self.draws - 1, alive

    def _fill(self) -> None:
        while len(self.pending) < self.slots:
            now = time.perf_counter()
            more = self.next_repetition < MAX_REPETITIONS
            plan_ends = now + self._estimate(self.plan_seconds, 0.3)
            if more and (plan_ends <= self.plan_until or not self.candidates and not self.pending):
                self._submit_plan(self.next_repetition)
                continue
            choice = None if self._decided() else self._next_runs()
            if choice is None:
                alive = [c for c in self.candidates if not c.dropped]
                if more and len(alive) <= 1 and plan_ends <= self.deadline:
                    self._submit_plan(self.next_repetition)  # the answer is clear: seek others
                    continue
                return
            j, candidates = choice
            fit = int((self.deadline - now) / self._estimate(self.run_seconds, 0.07))
            if fit < 1:
                if j == self.draws - 1 and all(j not in c.runs for c in self.candidates):
                    self.draws -= 1  # not begun after all
                return
            candidates = candidates[:fit]  # the field's order: the first ones first
            for c in candidates:
                c.in_flight.add(j)
            orders = [c.sequence for c in candidates]
            draw = self.draw(_FRESH_STREAM, j)
            job = (self.scene, orders, draw, self.active, self.weights)
            self._submit("run", _run_task, job, (j, candidates))

    def _propose(self, sequence, source: str) -> None:
        if not sequence:
            return
        for candidate in self.candidates:
            if candidate.sequence == sequence:
                break
        else:
            candidate = Candidate(list(sequence), [])
            self.candidates.append(candidate)
        candidate.sources.append(source)

    def _record(self, future, kind, payload, submitted) -> None:
        seconds = time.perf_counter() - submitted
        if kind == "plan":
            result = future.result()
            self.plan_seconds.append(seconds)
            if payload is None:
                self.nominal = result if result and result.sequence else None
                if result is not None:
                    self._propose(result.sequence, "nominal")
                    self._propose(result.second_sequence, "runner-up")
            else:
                self.repetitions[payload] = result
                if result is not None:
                    self._propose(result.sequence, f"repetition {payload}")
                    self._propose(result.second_sequence, f"runner-up of repetition {payload}")
            return
        j, candidates = payload
        self.run_seconds.append(seconds / len(candidates))
        outcomes = future.result()
        for c in candidates:
            c.in_flight.discard(j)
        if outcomes is None:
            self.bad_draws.add(j)
            return
        for c, outcome in zip(candidates, outcomes, strict=True):
            c.runs[j] = outcome
        self._drop_the_clearly_worse()

    def _decided(self) -> bool:
        """Whether more runs cannot change the answer much (the planning is over)."""
        if any(kind == "plan" for kind, _, _ in self.pending.values()) or not self.candidates:
            return False
        alive = [c for c in self.candidates if not c.dropped]
        return (len(alive) == 1 and len(alive[0].runs) >= ENOUGH_RUNS) or all(
            len(c.runs) >= MAX_RUNS for c in alive
        )

    def _drop_the_clearly_worse(self) -> None:
        """Drop a candidate whose damage exceeds the leader's, draw by draw, by more than two
        standard errors of the paired differences."""
        alive = [c for c in self.candidates if not c.dropped and c.runs]
        if len(alive) < 2:
            return
        leader = min(alive, key=lambda c: c.mean)
        for c in alive:
            common = sorted(set(c.runs) & set(leader.runs))
            if c is leader or len(common) < _MIN_RUNS_TO_DROP:
                continue
            diff = np.array([c.runs[j][0] - leader.runs[j][0] for j in common])
            if diff.mean() > 2.0 * diff.std(ddof=1) / math.sqrt(len(diff)):
                c.dropped = True

    def run(self) -> RobustPlan:
        self._submit_plan(None)
        scene = self.scene
        if self.active is not None:
            scene = scene.with_objects(scene.object(i) for i in self.active)
        for name, source in zip(_BASELINE_CANDIDATES, _BASELINE_SOURCES, strict=True):
            # orders that need no search: never worse than these
            self._propose(BASELINES[name](scene, np.random.default_rng(0)), source)
        while True:
            self._fill()
            if not self.pending:
                break
            left = max(self.end - time.perf_counter(), 0.0)
            timeout = left if self.stop is None else min(left, _STOP_POLL)
            done, _ = wait(list(self.pending), timeout=timeout, return_when=FIRST_COMPLETED)
            for future in done:
                self._record(future, *self.pending.pop(future))
            stopped = self.stop is not None and self.stop.is_set()
            if stopped or not done and left <= 0:  # abandon what is queued or still running
                for future in self.pending:
                    future.cancel()
                self.abandoned = bool(self.pending)
                break
        return self._answer()

    def _answer(self) -> RobustPlan:
        alive = [c for c in self.candidates if len(c.runs) >= _MIN_RUNS_TO_ANSWER and not c.dropped]
        common = set.intersection(*(set(c.runs) for c in alive)) if alive else set()

        def expected(c: Candidate) -> float:  # on the draws every live candidate has seen
            return float(np.mean([c.runs[j][0] for j in common])) if common else c.mean

        best = min(alive, key=expected) if alive else None
        if best is None and self.candidates:  # too few runs to overrule the nominal answer
            best = next((c for c in self.candidates if "nominal" in c.sources), self.candidates[0])
        repetitions = [self.repetitions[k] for k in sorted(self.repetitions)]
        final_poses = {}
        if best is not None and self.active is not None:  # where the cluster leaves the others
            carry_out = self._estimate(self.run_seconds, 0.07)
            if self.nominal is not None and best.sequence == self.nominal.sequence:
                final_poses = self.nominal.final_poses
            elif time.perf_counter() + carry_out <= self.end:  # else: they keep their poses
                draw = NoiseDraw(NOISELESS, self.entropy)
                run = execute(self.scene, best.sequence, draw=draw, active=self.active)
                final_poses = run.final_poses
        damages = best.damages if best else []
        return RobustPlan(
            sequence=best.sequence if best else None,
            expected_damage=best.mean if best else math.inf,
            damage_std=best.std if best else 0.0,
            damage_range=(min(damages), max(damages)) if damages else (math.inf, math.inf),
            lost_per_run=best.lost_per_run if best else 0.0,
            runs=len(damages),
            nominal=self.nominal,
            repetitions=repetitions,
            candidates=self.candidates,
            seconds=time.perf_counter() - self.start,
            final_poses=final_poses,
            complete=self.nominal is not None and self.nominal.complete,
            source=("nominal" if "nominal" in best.sources else best.sources[0]) if best else None,
        )
