"""Damage-avoiding manipulation sequence planning (Section 3.2, Algorithms 2-3, Section 6.1.4).

The search tree holds every removal order of the active objects. Each node removes one object
from the scene its parent left behind (the parent's final simulated state), and costs the
maximum weighted swept convex volume of the passive objects (Eq. 3.1). A sequence costs the
sum of its nodes; the cheapest sequence wins. The tree is traversed depth-first and pruned by
the rules of ``PRUNE_RULES`` (Section 6.1.4, the pruned columns of Table 2):

- ``known_subtree``: the same remaining objects at the same poses (within a tolerance) were
  already searched: their result is reused without simulation;
- ``cost_exceeded``: the branch cannot beat the best complete sequence. Every simulated node
  costs at least 1 (an object that does not move costs exactly 1), so a branch is cut as soon
  as its cost so far plus one per node still to come reaches the best total;
- ``active_moved``: the active object was pushed away during the approach, and again when it
  was grasped once more from where it lay (:mod:`mentalsim.removal`: the same removal that
  execution carries out);
- ``out_of_workspace``: an object fell out of the workspace;
- ``planning_failure``: no plannable grasp exists for the active object.

A node costs Eq. 3.1 saturated at ``NODE_COST_CAP``. If no sequence survives these rules
(every order drops something), a *relaxed* search decides instead, so that the robot still gets
an order: an object that falls out of the workspace is *lost*: it leaves the scene, is listed at
the end of the sequence (``PlanResult.lost``) and costs ``LOST_COST`` on top of its node
(:func:`mentalsim.cost.sequence_damage`, what the relaxed search minimises). Objects outside
the planned cluster may not be lost.

A pruned node is counted with all its descendants in its category; the tree size counts every
removal with at least one passive object (Eq. 6.1 without the root and the final removals:
40 nodes for four objects). ``exhaustive=True`` turns the first two off, for checking that
pruning never changes the optimum.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from mentalsim.cost import DEFAULT_WEIGHTS, LOST_COST, NODE_COST_CAP, sequence_damage
from mentalsim.noise import NOISELESS, Noise, NoiseDraw
from mentalsim.removal import removal_cost, remove_object, start_scene
from mentalsim.scene import Scene
from mentalsim.simulation import Physics

SIGNIFICANT_COST = 2.0  # a node costing more moved something significantly (Table 2)
REGRET_CAP = NODE_COST_CAP + LOST_COST  # regret of a pair whose inversion no order survives
KNOWN_TRANSLATION = 0.001  # metres: poses this close make a known subtree
KNOWN_ROTATION = 0.01  # radians


@dataclass(frozen=True)
class PruneRule:
    """A pruning rule of Section 6.1.4 and its column of Table 2 (Section 6.2.3)."""

    key: str  # its count in ``PlanResult.pruned``
    title: str  # its column title in the report and the dashboard
    paper_shares: tuple[float, ...] | None = None  # Table 2: scenes 1-4, total; None: not there


KNOWN_SUBTREE = PruneRule("known_subtree", "known subtree", (0.075, 0.026, 0.012, 0.0, 0.028))
COST_EXCEEDED = PruneRule("cost_exceeded", "costs exceed", (0.165, 0.183, 0.193, 0.41, 0.238))
ACTIVE_MOVED = PruneRule("active_moved", "active moved", (0.058, 0.252, 0.042, 0.081, 0.109))
OUT_OF_WORKSPACE = PruneRule("out_of_workspace", "out of workspace", (0.0, 0.0, 0.319, 0.07, 0.096))
PLANNING_FAILURE = PruneRule(
    "planning_failure", "planning failure", (0.05, 0.043, 0.017, 0.058, 0.042)
)
#: Every pruning rule, in Table 2's column order: the one place a rule is defined.
PRUNE_RULES = (KNOWN_SUBTREE, COST_EXCEEDED, ACTIVE_MOVED, OUT_OF_WORKSPACE, PLANNING_FAILURE)
PRUNE_CATEGORIES = tuple(rule.key for rule in PRUNE_RULES)


def pruned_counts(*counts: Mapping[str, int]) -> dict[str, int]:
    """Pruned nodes per rule, summed over ``counts`` (a rule missing from one counts 0), in
    ``PRUNE_RULES`` order; no ``counts``: all zero. The one way pruned nodes are added up."""
    total = dict.fromkeys(PRUNE_CATEGORIES, 0)
    for count in counts:
        for key in total:
            total[key] += count.get(key, 0)
    return total


def tree_size(n_active: int, extra_passive: bool = False) -> int:
    """Number of removal nodes with at least one passive object (40 for 4 objects)."""
    if n_active == 0:
        return 0
    below = tree_size(n_active - 1, extra_passive)
    if n_active == 1:
        return 1 if extra_passive else 0
    return n_active * (1 + below)


@dataclass
class PlanResult:
    """The outcome of planning one scene (one repetition)."""

    sequence: list[str] | None  # removal order, first removed first; None if none is feasible
    cost: float  # summed node costs of the sequence (Section 3.1), lost objects not included
    node_costs: list[float]
    second_sequence: list[str] | None  # the cheapest other complete sequence found
    second_cost: float
    second_node_costs: list[float]
    total_nodes: int
    simulated_nodes: int
    significant_nodes: int  # simulated nodes with cost > SIGNIFICANT_COST
    pruned: dict[str, int]  # pruned nodes per rule, in ``PRUNE_RULES`` order (``pruned_counts``)
    seconds: float
    physics_seconds: float
    final_poses: dict[str, list[float]] = field(default_factory=dict)  # extra passive objects
    relaxed: bool = False  # no strictly feasible sequence existed: the relaxed search decided
    lost: list[str] = field(default_factory=list)  # relaxed: objects that fell out, listed last
    complete: bool = True  # False: the time budget ended the search early (anytime result)
    regrasps: int = 0  # removals whose first grasp pushed the object, so it was grasped again
    # pair_regret[a][b]: a lower bound on how much more damage than the best the cheapest
    # sequence removing a before b does (objects in the order of ``active``; REGRET_CAP when
    # no feasible sequence does); None when clusters were planned apart
    pair_regret: list[list[float]] | None = None

    @property
    def damage(self) -> float:
        """What the search minimised: the node costs plus ``LOST_COST`` per lost object."""
        return sequence_damage(self.node_costs, len(self.lost)) if self.sequence else math.inf

    @property
    def pruned_nodes(self) -> int:
        return sum(self.pruned.values())

    @property
    def pruned_fraction(self) -> float:
        return self.pruned_nodes / self.total_nodes if self.total_nodes else 0.0

    def to_dict(self) -> dict:
        out = asdict(self)
        for key in ("cost", "second_cost"):
            if not math.isfinite(out[key]):
                out[key] = None
        out["pruned_fraction"] = self.pruned_fraction
        out["damage"] = self.damage if math.isfinite(self.damage) else None
        return out


@dataclass
class _Subtree:
    cost: float  # best completion damage below a state (inf: none feasible)
    order: tuple[str, ...]
    node_costs: tuple[float, ...]
    bound: float  # lower bound on completions cut by cost pruning (inf: nothing cut)
    final_poses: dict[str, np.ndarray]
    lost: tuple[str, ...] = ()  # relaxed: objects the best completion loses

    @property
    def exact(self) -> bool:
        return self.cost <= self.bound


class _Search:
    def __init__(
        self, physics, scene, active, *, draw, weights, exhaustive, relaxed, deadline, stop
    ):
        self.physics, self.scene, self.draw = physics, scene, draw
        self.rng = draw.search_rng()
        self.weights, self.exhaustive, self.relaxed = weights, exhaustive, relaxed
        self.deadline = deadline  # perf_counter time at which the search stops
        self.stop = stop  # or sooner, once this returns true
        self.interrupted = False
        self.extra = [i for i in scene.ids if i not in active]
        self.index = {object_id: k for k, object_id in enumerate(active)}
        # lower bounds on the damage of the cheapest sequence removing a before b
        self.pair_bound = np.full((len(active), len(active)), math.inf)
        self.pruned = pruned_counts()
        self.simulated = self.significant = self.regrasps = 0
        self.best = (math.inf, (), (), ())  # damage, order, node costs, lost objects
        self.second = (math.inf, (), (), ())
        self.cache: dict[frozenset, list[tuple[dict[str, np.ndarray], _Subtree]]] = {}

    def bound(self, prefix: tuple, lower: float) -> None:
        """Every completion of ``prefix`` does at least ``lower`` damage: bound the pairs such a
        completion can order (all but those where the prefix removed b and not a before it)."""
        index, bound = self.index, self.pair_bound
        done = [index[o] for o in prefix if o in index]
        allowed = np.ones(bound.shape, dtype=bool)
        for k, b in enumerate(done):
            allowed[:, b] = False
            allowed[done[:k], b] = True
        np.minimum(bound, np.where(allowed, lower, math.inf), out=bound)

    def offer(self, total: float, order: tuple, costs: tuple, lost: tuple) -> None:
        positions = [self.index[o] for o in order if o in self.index]
        for k, a in enumerate(positions):
            later = positions[k + 1 :]
            self.pair_bound[a, later] = np.minimum(self.pair_bound[a, later], total)
        if total < self.best[0]:
            self.best, self.second = (total, order, costs, lost), self.best
        elif total < self.second[0] and order != self.best[1]:
            self.second = (total, order, costs, lost)

    def regrets(self) -> list[list[float]]:
        """``pair_regret`` of the result (see :class:`PlanResult`)."""
        regret = np.minimum(self.pair_bound - self.best[0], REGRET_CAP)
        np.fill_diagonal(regret, 0.0)
        return np.maximum(regret, 0.0).round(6).tolist()

    def _lookup(self, remaining, poses):
        for known, result in self.cache.get(frozenset(remaining), ()):
            if all(_same_pose(poses[i], known[i]) for i in poses):
                return result
        return None

    def expand(self, state, remaining, acc, prefix, costs, lost) -> _Subtree:
        """Search below ``state``: ``remaining`` to remove, ``acc`` damage so far, ``lost``
        fallen out."""
        physics = self.physics
        in_scene = list(remaining) + self.extra
        if len(remaining) == 0 or (len(remaining) == 1 and not self.extra):
            self.offer(acc, prefix + tuple(remaining) + lost, costs, lost)
            physics.restore(state)
            return _Subtree(0.0, tuple(remaining), (), math.inf, physics.poses(self.extra))
        physics.restore(state)
        poses = physics.poses(in_scene)
        size = tree_size(len(remaining), bool(self.extra))
        if not self.exhaustive:
            known = self._lookup(remaining, poses)
            if known is not None and known.exact:
                self.pruned[KNOWN_SUBTREE.key] += size
                if math.isfinite(known.cost):
                    order = prefix + known.order + lost
                    self.offer(acc + known.cost, order, costs + known.node_costs, known.lost + lost)
                    self.bound(prefix, acc + known.cost)
                return known
        # nodes still to come below this one, each costing >= 1 (a lost one costs LOST_COST >= 1)
        min_rest = len(remaining) - (1 if self.extra else 2)
        best = _Subtree(math.inf, (), (), math.inf, {})
        below = tree_size(len(remaining) - 1, bool(self.extra))
        order = list(remaining)
        if self.draw.noise.shuffle:
            self.rng.shuffle(order)
        for active in order:
            if time.perf_counter() > self.deadline or self.stop is not None and self.stop():
                self.interrupted = True  # anytime: out of time, keep the best sequence found
                self.bound(prefix, acc + 1 + min_rest)
                break
            rest = tuple(r for r in remaining if r != active)
            if not self.exhaustive and acc + 1 + min_rest >= self.best[0]:
                self.pruned[COST_EXCEEDED.key] += 1 + below
                best.bound = min(best.bound, 1 + min_rest)
                self.bound(prefix + (active,), acc + 1 + min_rest)
                continue
            physics.restore(state)
            passive = [i for i in in_scene if i != active]
            removal = remove_object(physics, self.scene, active, passive, self.draw)
            if removal is None:
                self.pruned[PLANNING_FAILURE.key] += 1 + below
                continue
            self.regrasps += removal.regrasped
            if removal.active_moved:
                self.pruned[ACTIVE_MOVED.key] += 1 + below
                continue
            fallen = tuple(removal.out_of_workspace)
            if fallen and (not self.relaxed or set(fallen) & set(self.extra)):
                self.pruned[OUT_OF_WORKSPACE.key] += 1 + below
                continue
            cost = removal_cost(physics, removal, self.weights)
            damage = cost + LOST_COST * len(fallen)
            self.simulated += 1
            self.significant += cost > SIGNIFICANT_COST
            if not self.exhaustive and acc + damage + min_rest >= self.best[0]:
                self.pruned[COST_EXCEEDED.key] += below
                best.bound = min(best.bound, damage + min_rest)
                self.bound(prefix + (active,), acc + damage + min_rest)
                continue
            for object_id in fallen:  # relaxed: a fallen object is lost, not removed
                physics.park(object_id)
            rest = tuple(r for r in rest if r not in fallen)
            child = physics.save()
            sub = self.expand(
                child, rest, acc + damage, prefix + (active,), costs + (cost,), lost + fallen
            )
            physics.discard(child)
            if damage + sub.cost < best.cost:
                best.cost = damage + sub.cost
                best.order = (active,) + sub.order + fallen
                best.node_costs = (cost,) + sub.node_costs
                best.final_poses = sub.final_poses
                best.lost = sub.lost + fallen
            best.bound = min(best.bound, damage + sub.bound)
        self.cache.setdefault(frozenset(remaining), []).append((poses, best))
        return best


def _same_pose(a: np.ndarray, b: np.ndarray) -> bool:
    if np.linalg.norm(a[:3] - b[:3]) > KNOWN_TRANSLATION:
        return False
    return abs(float(a[3:] @ b[3:])) >= math.cos(KNOWN_ROTATION / 2)


def plan(
    scene: Scene,
    *,
    rng: np.random.Generator | None = None,
    noise: Noise = NOISELESS,
    weights=DEFAULT_WEIGHTS,
    exhaustive: bool = False,
    active: list[str] | None = None,
    time_budget: float = math.inf,
    draw: NoiseDraw | None = None,
    stop: Callable[[], bool] | None = None,
) -> PlanResult:
    """Plan the cheapest removal sequence of a scene by mental simulation (Algorithm 3).

    Parameters
    ----------
    scene : Scene
        The scene as perceived (validated; interpenetration is checked here).
    rng : numpy.random.Generator, optional
        Source of all injected noise; ``default_rng(0)`` if omitted. The plan meets the noise
        of ``NoiseDraw.from_rng(rng, noise)``: :func:`mentalsim.damage.execute` with an equal
        ``rng`` meets the same, so an order costs the same planned and carried out.
    noise : Noise
        Injected perception, grasp, friction and planner noise (``NOISELESS``: nominal plan).
    draw : NoiseDraw, optional
        The realised noise to plan under, instead of ``rng`` and ``noise``.
    weights : sequence of 6 floats
        Pose weights of Eq. 3.2 (Eq. 3.3 by default).
    exhaustive : bool
        Search the whole tree without explicit pruning (for checking).
    active : list of str, optional
        The objects to remove (a cluster, Section 6.1.3); the others stay in the scene as
        passive objects throughout. All objects by default.
    time_budget : float
        Seconds after which the search stops (``PlanResult.complete`` is then false) and
        returns the best complete sequence found so far, or none (``sequence`` is ``None``)
        if it found none yet; the relaxed search too only runs within the budget.
    stop : callable, optional
        Checked with the budget at each node: once it returns true the search stops as at the
        end of the budget (a server's request whose client went away).
    """
    if draw is None:
        draw = NoiseDraw.from_rng(np.random.default_rng(0) if rng is None else rng, noise)
    active = scene.ids if active is None else [i for i in scene.ids if i in set(active)]
    start = time.perf_counter()
    with Physics(scene) as physics:
        start_scene(physics, scene, draw)
        root = physics.save()
        for relaxed in (False, True):
            search = _Search(
                physics,
                scene,
                active,
                draw=draw,
                weights=weights,
                exhaustive=exhaustive,
                relaxed=relaxed,
                deadline=start + time_budget,
                stop=stop,
            )
            result = search.expand(root, tuple(active), 0.0, (), (), ())
            if math.isfinite(search.best[0]) or search.interrupted:
                break
        physics.discard(root)
        physics_seconds = physics.timer.seconds
    return _plan_result(search, result, len(active), start, physics_seconds)


def _plan_result(
    search: _Search, result: _Subtree, n_active: int, start: float, physics_seconds: float
) -> PlanResult:
    """The :class:`PlanResult` of a finished search whose root subtree is ``result``."""
    best_damage, best_order, best_costs, lost = search.best
    second_damage, second_order, second_costs, _ = search.second
    found, second_found = math.isfinite(best_damage), math.isfinite(second_damage)
    return PlanResult(
        sequence=list(best_order) if found else None,
        cost=sum(best_costs) if found else math.inf,
        node_costs=list(best_costs),
        second_sequence=list(second_order) if second_found else None,
        second_cost=sum(second_costs) if second_found else math.inf,
        second_node_costs=list(second_costs),
        total_nodes=tree_size(n_active, bool(search.extra)),
        simulated_nodes=search.simulated,
        significant_nodes=search.significant,
        pruned=search.pruned,
        seconds=time.perf_counter() - start,
        physics_seconds=physics_seconds,
        final_poses={k: v.tolist() for k, v in result.final_poses.items()},
        relaxed=search.relaxed,
        lost=list(lost),
        complete=not search.interrupted,
        regrasps=search.regrasps,
        pair_regret=search.regrets() if found else None,
    )
