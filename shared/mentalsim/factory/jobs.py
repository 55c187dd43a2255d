"""The data factory's job lifecycle (Section 5, Algorithm 4 lines 5-9): store, execute, reap.

Data flows one way with ids only between stages: :func:`enqueue_scenes` stores a campaign's
scenes and their jobs and returns the job ids to send to the broker; a worker calls
:func:`execute_job` with a job id, which plans the variant's search tree with all its
repetitions and stores samples and features in one transaction. The jobs table is the truth:

- a job is started at most ``max_attempts`` times; a worker that dies mid-task leaves the job
  ``running`` with an attempt counted, and the broker redelivers the message (late
  acknowledgement); when the cap is reached the job fails with its reason;
- a running job whose heartbeat went stale is requeued by :func:`reap_stale_jobs`;
- storing is idempotent: samples are unique per (variant, repetition), so a duplicate delivery
  after a broker restart stores nothing twice.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import timedelta
from enum import StrEnum
from typing import Annotated, Any, Literal

import numpy as np
import pydantic
import pydantic.dataclasses
from celery.exceptions import SoftTimeLimitExceeded
from pydantic import ConfigDict, Field, InstanceOf, StrictInt
from sqlalchemy import Text, func, literal, or_, select, update
from sqlalchemy.exc import OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.errors import ConflictError, MentalsimError, SceneError
from mentalsim.factory.storage import (
    Campaign,
    Evaluation,
    Features,
    Job,
    JobStatus,
    Sample,
    Scene,
    ScenePost,
    Variant,
    Worker,
    WorkerState,
    WorkerStatus,
    database_now,
    db_utcnow,
)
from mentalsim.factory.training import PAIR_WEIGHTS, REJECTED_SAMPLES, Policy
from mentalsim.scenarios import (
    Scenario,
    is_builtin,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)
from mentalsim.scene import Scene as SceneModel
from mentalsim.scene import parse_scene

log = logging.getLogger("mentalsim.factory.jobs")

#: What a job's work function returns: sample rows and, optionally, the variant's features.
WorkResult = tuple[list[dict[str, Any]], dict[str, Any] | None]


class JobError(MentalsimError):
    """A job cannot be done: its reason is stored with the failed job."""


#: The number of initial scenes of a trained campaign (batch 0): two training scenes and one test
#: scene at least.
Initial = Annotated[
    StrictInt, Field(ge=3, le=1000, description="base scenes of batch 0 (paper: 10)")
]


@pydantic.dataclasses.dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class CampaignSpec:
    """What a campaign plans, validated once, here: a bad option raises pydantic's
    ``ValidationError`` naming it. The API's request schema is derived from these fields
    (``mentalsim_api.schemas.CampaignCreate``), the CLI's options carry their names."""

    name: Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[\w.-]+$")]
    #: A built-in scenario's name, a user scenario's file, or the scenario itself; a user
    #: scenario is stored by value with the campaign (:func:`campaign_scenario`).
    scenario: str | InstanceOf[Scenario]
    object_set: list[str]
    variants: Annotated[
        StrictInt, Field(ge=1, le=100, description="noisy variants per base scene (paper: 5)")
    ] = 5
    repetitions: Annotated[
        StrictInt, Field(ge=1, le=1000, description="plans per variant, for w_ij (paper: 100)")
    ] = 100
    seed: Annotated[StrictInt, Field(ge=0, le=2**31, description="seed of the scenes")] = 0
    noise: Annotated[
        float, Field(ge=0, le=10, allow_inf_nan=False, description="scale of the planning noise")
    ] = 1.0
    #: A trained campaign (Algorithm 4, ``mentalsim campaign create``): the trainer plans it
    #: batch by batch. ``None`` for a campaign that is only planned (``mentalsim enqueue``).
    initial: Initial | None = None
    batch: Annotated[StrictInt, Field(ge=1, le=1000, description="base scenes per later batch")] = 5
    max_scenes: Annotated[
        StrictInt, Field(ge=3, le=10_000, description="base scenes in all (paper: 80)")
    ] = 80
    types: list[str] | None = None
    #: The training policy (:class:`mentalsim.factory.training.Policy`); None: its default.
    rejected_samples: Literal[REJECTED_SAMPLES] | None = Field(
        None,
        description="samples of a batch whose model the gate rejects: left out of later "
        "trainings (discard, Algorithm 4 line 8) or kept; null: the trainer's default",
    )
    pair_weights: Literal[PAIR_WEIGHTS] | None = Field(
        None,
        description="pairwise examples weigh alike (none) or by the planner's regret of their "
        "inversion (regret); null: the trainer's default",
    )

    def __post_init__(self) -> None:
        if self.initial is not None and self.max_scenes < self.initial:
            raise ValueError(
                f"max_scenes ({self.max_scenes}) must not be below initial ({self.initial})"
            )


class CampaignSpecError(MentalsimError):
    """A campaign option is out of its bounds."""


def campaign_spec(*, spelling: Callable[[str], str] = str, **options: Any) -> CampaignSpec:
    """``CampaignSpec(**options)``, or a :class:`CampaignSpecError` naming every bad option as
    ``spelling`` spells it (the CLI: ``--max-scenes``)."""
    try:
        return CampaignSpec(**options)
    except pydantic.ValidationError as error:
        problems = [
            f"{spelling(str(e['loc'][0]))}: {e['msg']}, got {e['input']!r}"
            if e["loc"]
            else str(e.get("ctx", {}).get("error", e["msg"]))
            for e in error.errors()
        ]
        raise CampaignSpecError("; ".join(problems)) from None


def get_or_create_campaign(session: Session, spec: CampaignSpec) -> Campaign:
    """The campaign named ``spec.name``, created from ``spec`` (:func:`new_campaign`) if it does
    not exist yet."""
    campaign = session.scalar(select(Campaign).where(Campaign.name == spec.name))
    return campaign if campaign is not None else new_campaign(session, spec)


def new_campaign(session: Session, spec: CampaignSpec) -> Campaign:
    """Add the campaign ``spec`` describes (its params: :func:`campaign_params`). A name taken
    meanwhile raises ``IntegrityError`` at the flush."""
    scenario = spec_scenario(spec)
    campaign = Campaign(
        name=spec.name,
        scenario=scenario.name,
        object_set=list(spec.object_set),
        params=campaign_params(spec, scenario),
    )
    session.add(campaign)
    session.flush()
    return campaign


def campaign_params(spec: CampaignSpec, scenario: Scenario) -> dict[str, Any]:
    """The ``campaigns.params`` of ``spec``: its variants' features are computed in the feature
    encoding that is the default now, a trained campaign's policy options left None get the
    defaults of now, and a user scenario is stored by value."""
    from mentalsim.features import DEFAULT_ENCODING  # pybullet only where features are made

    params = {} if is_builtin(scenario) else {"scenario": scenario_to_dict(scenario)}
    params |= {
        "variants": spec.variants,
        "repetitions": spec.repetitions,
        "seed": spec.seed,
        "noise": spec.noise,
        "feature_encoding": DEFAULT_ENCODING,
    }
    if spec.initial is not None:
        params |= {
            "initial": spec.initial,
            "batch": spec.batch,
            "max_scenes": spec.max_scenes,
            "types": list(spec.types) if spec.types else None,
        } | asdict(Policy.named(spec.rejected_samples, spec.pair_weights))
    return params


def spec_scenario(spec: CampaignSpec) -> Scenario:
    """The scenario ``spec`` names (a file is read here, on the machine that creates it)."""
    return spec.scenario if isinstance(spec.scenario, Scenario) else load_scenario(spec.scenario)


def campaign_scenario(campaign: Campaign) -> Scenario:
    """A campaign's scenario: a built-in by its name, a user scenario from the value stored
    with the campaign, so that the trainer on any machine generates its scenes."""
    stored = (campaign.params or {}).get("scenario")
    if stored is None:
        return load_scenario(campaign.scenario)
    return scenario_from_dict(stored, f"campaign {campaign.name!r}.scenario")


def next_scene_index(session: Session, campaign_name: str) -> int:
    """Index the next base scene of a campaign gets (0 for a new campaign)."""
    return session.scalar(
        select(func.coalesce(func.max(Scene.index) + 1, 0))
        .join(Campaign, Scene.campaign_id == Campaign.id)
        .where(Campaign.name == campaign_name)
    )


def enqueue_scenes(
    session: Session,
    campaign: Campaign,
    scenes: list[list[SceneModel]],
    *,
    splits: list[str] | None = None,
    batch: int = 0,
    first: int | None = None,
) -> list[int]:
    """Store base scenes (each a list of variants) with one queued job per variant.

    ``first``: the index the scenes were generated for (scene s is drawn from its index). If
    the campaign has grown since (another enqueue stored scenes meanwhile), storing them at
    the next index would store the same scenes twice: :class:`ConflictError` instead.
    """
    start = next_scene_index(session, campaign.name)
    if first is not None and first != start:
        raise ConflictError(
            f"campaign {campaign.name!r} grew from scene {first} to {start} while these scenes "
            "were generated"
        )
    job_ids = []
    for offset, group in enumerate(scenes):
        split = splits[offset] if splits else "train"
        scene = Scene(campaign_id=campaign.id, index=start + offset, split=split, batch=batch)
        session.add(scene)
        session.flush()
        for number, variant_scene in enumerate(group):
            variant = Variant(scene_id=scene.id, variant=number, scene_json=variant_scene.to_dict())
            session.add(variant)
            session.flush()
            job = Job(variant_id=variant.id, campaign_id=campaign.id)
            session.add(job)
            session.flush()
            job_ids.append(job.id)
    return job_ids


def post_scenes(
    session: Session,
    campaign: Campaign,
    scenes: list[SceneModel],
    *,
    key: str | None = None,
) -> tuple[list[int], bool]:
    """Queue posted scenes of a planning campaign (one variant each); returns the job ids and
    whether they are those of an earlier post with the same idempotency ``key`` (nothing new
    is stored then).

    Raises
    ------
    SceneError
        A scene of another scenario or object set than the campaign's.
    ConflictError
        A trained campaign (its scenes are the trainer's, batch by batch, Algorithm 4), or a
        ``key`` used before with other scenes.
    """
    if "initial" in (campaign.params or {}):
        raise ConflictError(
            f"campaign {campaign.name!r} is trained batch by batch: the trainer generates its "
            "scenes; post scenes to a planning campaign (mentalsim enqueue --campaign NAME)"
        )
    for number, scene in enumerate(scenes):
        types = sorted(o.type.name for o in scene.objects)
        if scene.scenario.name != campaign.scenario or types != sorted(campaign.object_set):
            raise SceneError(
                f"scenes[{number}]: a {scene.scenario.name} scene of {types}; campaign "
                f"{campaign.name!r} plans {campaign.scenario} scenes of "
                f"{sorted(campaign.object_set)}"
            )
    digest = hashlib.sha256(
        json.dumps([s.to_dict() for s in scenes], sort_keys=True).encode()
    ).hexdigest()
    if key is not None:
        earlier = session.scalar(
            select(ScenePost).where(ScenePost.campaign_id == campaign.id, ScenePost.key == key)
        )
        if earlier is not None:
            if earlier.digest != digest:
                raise ConflictError(f"Idempotency-Key {key!r} was used with other scenes")
            return list(earlier.job_ids), True
    job_ids = enqueue_scenes(session, campaign, [[s] for s in scenes])
    if key is not None:
        session.add(ScenePost(campaign_id=campaign.id, key=key, digest=digest, job_ids=job_ids))
        session.flush()
    return job_ids, False


def plan_variant(scene_json: dict, params: dict, entropy: tuple[int, ...]) -> WorkResult:
    """Plan one variant ``params["repetitions"]`` times in this process (one core)."""
    from mentalsim.noise import Noise
    from mentalsim.repetitions import plan_repetitions

    scene = parse_scene(scene_json)
    # the features first: a scene they fail on (a type without a calibration) fails before
    # the planning rather than after it; campaigns made before encodings existed have the paper's
    features = _features(scene, params.get("feature_encoding", "paper"))
    result = plan_repetitions(
        scene,
        int(params.get("repetitions", 1)),
        seed=entropy,
        noise=Noise().scaled(float(params.get("noise", 1.0))),
        processes=1,
    )
    samples = []
    for repetition, p in zip(result.numbers, result.plans, strict=True):
        samples.append(
            {
                "repetition": repetition,
                "sequence": p.sequence,
                "cost": p.cost if np.isfinite(p.cost) else None,
                "node_costs": p.node_costs,
                "second_cost": p.second_cost if np.isfinite(p.second_cost) else None,
                "second_node_costs": p.second_node_costs,
                "pruned": p.pruned,
                "total_nodes": p.total_nodes,
                "simulated_nodes": p.simulated_nodes,
                "significant_nodes": p.significant_nodes,
                "relaxed": p.relaxed,
                "lost": p.lost,
                "seconds": p.seconds,
            }
        )
    return samples, features


def _features(scene: SceneModel, encoding: str) -> dict[str, Any] | None:
    """The variant's features, and the pairwise regrets of its nominal exhaustive search (what
    getting each pair wrong costs: the damage-aware training weights)."""
    from mentalsim.clustering import MAX_CLUSTER
    from mentalsim.features import scene_features
    from mentalsim.planner import plan

    features = scene_features(scene, encoding=encoding)
    regret = plan(scene, exhaustive=True).pair_regret if len(scene.ids) <= MAX_CLUSTER else None
    return {
        "labels": scene.ids,
        "names": list(features.names),
        "values": features.values.tolist(),
        "pair_regret": regret,
    }


class _Heartbeat(threading.Thread):
    """Touches a running job's heartbeat until stopped, so the reaper leaves it alone."""

    def __init__(self, sessions: sessionmaker, claim: _Claim, every: float):
        super().__init__(daemon=True, name=f"heartbeat-{claim.job_id}")
        self.sessions, self.claim, self.job_id, self.every = sessions, claim, claim.job_id, every
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.every):
            try:
                with self.sessions.begin() as session:
                    session.execute(
                        update(Job).where(*self.claim.fence).values(heartbeat_at=db_utcnow())
                    )
            except SQLAlchemyError as error:  # a locked or lost database: beat again next time
                log.warning("job %s: heartbeat not stored (%s); retrying", self.job_id, error)

    def stop(self) -> None:
        self.stopped.set()
        self.join()


@dataclass(frozen=True)
class _Claim:
    """One attempt of one job by one worker. Every write of the attempt is fenced by it: once
    the job was reaped and taken by another attempt, a late write of this one (a worker that
    was presumed lost) changes nothing."""

    job_id: int
    attempt: int
    worker: str

    @property
    def fence(self) -> tuple:
        return (Job.id == self.job_id, Job.status == JobStatus.RUNNING,
                Job.attempts == self.attempt, Job.worker == self.worker)  # fmt: skip


def _fail(sessions: sessionmaker, claim: _Claim, reason: str) -> Outcome:
    with sessions.begin() as session:
        changed = session.execute(
            update(Job)
            .where(*claim.fence)
            .values(status=JobStatus.FAILED, error=reason[:2000], finished_at=db_utcnow())
        ).rowcount
    return Outcome.FAILED if changed else Outcome.SUPERSEDED


class Outcome(StrEnum):
    """What :func:`execute_job` did with a job: the worker task's result."""

    DONE = "done"  # planned, its samples and features stored
    FAILED = "failed"  # given up, its reason in ``jobs.error``
    RETRY = "retry"  # queued again after an error that may pass
    BUSY = "busy"  # a duplicate delivery: another worker holds the job
    SUPERSEDED = "superseded"  # this attempt was reaped and another took over: nothing written
    MISSING = "missing"  # no such job


def execute_job(
    sessions: sessionmaker,
    job_id: int,
    *,
    worker: str,
    max_attempts: int,
    heartbeat: float,
    stale_after: float,
    work: Callable[[dict, dict, tuple[int, ...]], WorkResult] = plan_variant,
) -> Outcome:
    """Run one job; returns what became of it (:class:`Outcome`).

    Safe to call twice for the same job: a finished job is left alone. A database that is
    locked or away while the job is claimed is tried again (:data:`CLAIM_RETRIES`): left
    unclaimed, the job would wait for its message to be resent.
    """
    for wait in (*CLAIM_RETRIES, None):
        try:
            claimed = _claim(sessions, job_id, worker, max_attempts, stale_after)
            break
        except OperationalError as error:  # locked, restarting: nothing of the claim is written
            if wait is None:
                raise
            log.warning("job %s: claim failed (%s), again in %g s", job_id, error, wait)
            time.sleep(wait)
    if isinstance(claimed, str):
        return claimed
    claim, variant_id, scene_json, params, entropy = claimed
    beat = _Heartbeat(sessions, claim, heartbeat)
    beat.start()
    try:  # beating until stored: a store retried through an outage is no lost worker
        return _plan_and_store(sessions, claim, variant_id, work, scene_json, params, entropy)
    finally:
        beat.stop()


#: Seconds between the tries of claiming a job while its database is locked or away.
CLAIM_RETRIES = (1.0, 4.0, 16.0)


def _claim(sessions, job_id, worker, max_attempts, stale_after):
    """Claim job ``job_id`` for ``worker`` in one transaction: what :func:`execute_job` returns
    if it cannot be run, else the claim, the variant's id and scene, the params and entropy."""
    with sessions.begin() as session:
        job = session.get(Job, job_id, with_for_update=True)
        if job is None:
            return Outcome.MISSING
        if job.status in (JobStatus.DONE, JobStatus.FAILED):
            return Outcome(job.status)
        now = database_now(session)  # every host's liveness by one clock (R5)
        if (
            job.status == JobStatus.RUNNING
            and job.heartbeat_at
            and job.heartbeat_at > now - timedelta(seconds=stale_after)
        ):
            return Outcome.BUSY  # a duplicate delivery while another worker is on it
        if job.attempts >= max_attempts:
            job.status, job.finished_at = JobStatus.FAILED, now
            job.error = f"gave up after {job.attempts} attempts: the worker was lost each time" + (
                f" (last error: {job.error})" if job.error else ""
            )
            return Outcome.FAILED
        job.attempts += 1
        job.status, job.worker = JobStatus.RUNNING, worker
        job.started_at = job.heartbeat_at = now
        variant = session.get(Variant, job.variant_id)
        scene = session.get(Scene, variant.scene_id)
        campaign = session.get(Campaign, job.campaign_id)
        scene_json, params = variant.scene_json, dict(campaign.params)
        entropy = (int(params.get("seed", 0)), scene.index, variant.variant)
        claim = _Claim(job_id, job.attempts, worker)
        return claim, variant.id, scene_json, params, entropy


def _plan_and_store(sessions, claim, variant_id, work, scene_json, params, entropy) -> Outcome:
    """Plan the claimed job, then store it (:data:`STORE_RETRIES`) or queue it again."""
    start = time.perf_counter()
    try:
        samples, features = work(scene_json, params, entropy)
    except MentalsimError as error:  # the scene itself is bad: retrying cannot help
        return _fail(sessions, claim, f"{type(error).__name__}: {error}")
    except SoftTimeLimitExceeded:  # it would take as long again: fail now, saying why
        return _fail(
            sessions, claim,
            "soft time limit exceeded (MENTALSIM_TASK_SOFT_LIMIT): planning this variant "
            "takes longer than the limit; fewer repetitions or a higher limit",
        )  # fmt: skip
    except Exception as error:  # anything else may be transient: queue it again, count it
        with sessions.begin() as session:
            changed = session.execute(
                update(Job)
                .where(*claim.fence)
                .values(
                    status=JobStatus.QUEUED,
                    worker=None,
                    sent_at=None,
                    error=f"{type(error).__name__}: {error}",
                )  # fmt: skip
            ).rowcount
        return Outcome.RETRY if changed else Outcome.SUPERSEDED
    seconds = time.perf_counter() - start
    for wait in STORE_RETRIES:
        try:
            return _store(sessions, claim, variant_id, samples, features, seconds)
        except SQLAlchemyError as error:  # the database, not the job: retry, then requeue
            log.warning("job %s: store failed (%s), again in %g s", claim.job_id, error, wait)
            time.sleep(wait)
    try:
        return _store(sessions, claim, variant_id, samples, features, seconds)
    except SQLAlchemyError as error:
        reason = f"store failed ({type(error).__name__})"
        return requeue(sessions, [claim.job_id], reason, fence=claim.fence)


#: Seconds between the tries of storing a planned job before it is requeued uncharged.
STORE_RETRIES = (1.0, 4.0, 16.0)


def requeue(sessions: sessionmaker, job_ids: list[int], reason: str, *, fence=()) -> Outcome:
    """Put running jobs back in the queue without a message (:func:`dispatch` sends them), for
    a fault that is not theirs (a store that failed, a worker shut down by its operator): the
    attempt is not counted. ``fence``: more conditions on the rows.
    Returns :attr:`Outcome.RETRY`."""
    if job_ids:
        with sessions.begin() as session:
            session.execute(
                update(Job)
                .where(Job.id.in_(job_ids), Job.status == JobStatus.RUNNING, *fence)
                .values(
                    status=JobStatus.QUEUED,
                    worker=None,
                    sent_at=None,
                    error=f"requeued: {reason}",
                    attempts=Job.attempts - 1,
                )  # fmt: skip
            )
    return Outcome.RETRY


def requeue_failed(session: Session, campaign: Campaign | None = None) -> int:
    """Queue failed jobs again with fresh attempts (``mentalsim jobs requeue --failed``), of
    one campaign or all; returns how many. Their earlier reason stays in ``error``."""
    where = [Job.status == JobStatus.FAILED]
    if campaign is not None:
        where.append(Job.campaign_id == campaign.id)
    result = session.execute(
        update(Job)
        .where(*where)
        .values(
            status=JobStatus.QUEUED,
            attempts=0,
            worker=None,
            sent_at=None,
            finished_at=None,
            error=literal("requeued by the operator; was: ", Text) + func.coalesce(Job.error, ""),
        )  # fmt: skip
    )
    return result.rowcount


def _store(sessions, claim: _Claim, variant_id, samples, features, seconds) -> Outcome:
    """Samples, features and the job's completion in one transaction; duplicates are skipped.
    Returns ``"done"``, or ``"superseded"`` (nothing stored) when another attempt holds the job.

    Samples of a batch the gate has judged already (a job that finished late) follow its
    verdict: under the discard policy a rejected batch's samples are stored rejected, as its
    others were marked (Algorithm 4, line 8), so they never reach a later training set."""

    with sessions.begin() as session:
        finished = session.execute(
            update(Job)
            .where(*claim.fence)
            .values(status=JobStatus.DONE, finished_at=db_utcnow(), seconds=seconds, error=None)
        ).rowcount
        if not finished:
            return Outcome.SUPERSEDED  # the other attempt stores the same samples (same entropy)
        known = set(
            session.scalars(select(Sample.repetition).where(Sample.variant_id == variant_id))
        )
        scene = session.get(Scene, session.get(Variant, variant_id).scene_id)
        campaign = session.get(Campaign, scene.campaign_id)
        verdict = session.scalar(
            select(Evaluation.promoted).where(
                Evaluation.campaign_id == campaign.id, Evaluation.batch == scene.batch
            )
        )
        rejected = (
            verdict is False
            and Policy.of(campaign.params).rejected_samples == "discard"
            and _discarded(session, campaign.id, scene.batch)  # not when a pin kept the champion
        )
        for row in samples:
            if row["repetition"] not in known:
                session.add(
                    Sample(variant_id=variant_id, job_id=claim.job_id, **row, rejected=rejected)
                )
        if features is not None and session.get(Features, variant_id) is None:
            session.add(Features(variant_id=variant_id, **features))
    return Outcome.DONE


#: Job ids per send and per ``sent_at`` update: far below PostgreSQL's 65,535 bound
#: parameters, and a failure loses the bookkeeping of one chunk at most.
SEND_CHUNK = 1000
#: Job ids one :func:`dispatch` sends at most; the rest goes at the next tick, so a tick stays
#: shorter than the reaper lock.
DISPATCH_LIMIT = 10_000


def send_and_mark(
    sessions: sessionmaker, send: Callable[[list[int]], list[int]], job_ids: list[int]
) -> list[int]:
    """Hand ``job_ids`` to the broker chunk by chunk (:data:`SEND_CHUNK`) and mark each chunk
    sent (:func:`mark_sent`); returns the ids sent. Every send of job ids goes through it
    (:func:`send_queued`, :func:`dispatch`).

    The guarantee: a job whose message the broker took is marked sent (unless a worker took the
    job meanwhile, :func:`mark_sent`). When the broker fails midway, the ids it took before are
    marked and its error is raised; the rest stay queued and unsent, so the next
    :func:`dispatch` (a worker's reaper tick) sends them. ``send`` is
    :func:`mentalsim.factory.queue.send_jobs` bound to a Celery app: its error carries the ids
    it sent before (``sent``)."""
    handed: list[int] = []
    for start in range(0, len(job_ids), SEND_CHUNK):
        before = _database_now(sessions)
        try:
            sent = send(job_ids[start : start + SEND_CHUNK])
        except MentalsimError as error:
            mark_sent(sessions, getattr(error, "sent", []), before)
            raise
        mark_sent(sessions, sent, before)
        handed += sent
    return handed


def send_queued(sessions: sessionmaker, send: Callable[[list[int]], list[int]],
                job_ids: list[int]) -> bool:  # fmt: skip
    """:func:`send_and_mark` for a producer (the API, the trainer, the CLI): returns whether
    all were sent. A broker that is down (:class:`mentalsim.factory.queue.BrokerUnavailable`)
    is logged, not raised: the rest stay queued and a worker's :func:`dispatch` sends them."""
    from mentalsim.factory.queue import BrokerUnavailable

    try:
        send_and_mark(sessions, send, job_ids)
    except BrokerUnavailable as error:
        log.warning("%s; the jobs stay queued and the workers send them", error)
        return False
    return True


def dispatch(
    sessions: sessionmaker,
    send: Callable[[list[int]], list[int]],
    *,
    queue_empty: bool = False,
    resend_after: float = 120.0,
    limit: int = DISPATCH_LIMIT,
) -> int:
    """Send up to ``limit`` queued jobs that have no message; returns how many were sent.

    A job has no message when it was enqueued while the broker was down or was requeued. With
    ``queue_empty`` (the broker's queue holds nothing), a job still queued ``resend_after``
    seconds after its message was sent lost that message (a broker restart while a worker was
    taking it): it is sent again; a duplicate would be harmless. Sent by :func:`send_and_mark`:
    a broker error is raised after the jobs sent before it are marked.
    """
    with sessions() as session:
        lost = Job.sent_at < database_now(session) - timedelta(seconds=resend_after)
        waiting = or_(Job.sent_at.is_(None), lost) if queue_empty else Job.sent_at.is_(None)
        unsent = list(session.scalars(
            select(Job.id).where(Job.status == JobStatus.QUEUED, waiting).order_by(Job.id)
            .limit(limit)
        ))  # fmt: skip
    return len(send_and_mark(sessions, send, unsent))


def _discarded(session: Session, campaign_id: int, batch: int) -> bool:
    """Whether the gate discarded the batch's samples (Algorithm 4 line 8): a rejection that
    a pinned champion caused discards nothing (``registry.rollback``)."""
    return (
        session.scalar(
            select(Sample.id)
            .join(Variant, Variant.id == Sample.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(
                Scene.campaign_id == campaign_id, Scene.batch == batch, Sample.rejected.is_(True)
            )
            .limit(1)
        )
        is not None
    )


def _database_now(sessions: sessionmaker):
    with sessions() as session:
        return database_now(session)


def mark_sent(sessions: sessionmaker, job_ids: list[int], before) -> None:
    """Record that ``job_ids``' messages were sent at ``before`` (the database's time taken just
    before sending), chunk by chunk. A job a worker took since then is left alone: if its attempt
    failed and requeued it without a message, marking it sent would hide it from
    :func:`dispatch` forever."""
    for start in range(0, len(job_ids), SEND_CHUNK):
        with sessions.begin() as session:
            session.execute(
                update(Job)
                .where(
                    Job.id.in_(job_ids[start : start + SEND_CHUNK]),
                    Job.status == JobStatus.QUEUED,
                    or_(Job.started_at.is_(None), Job.started_at < before),
                )
                .values(sent_at=before)
            )


def reap_stale_jobs(sessions: sessionmaker, *, stale_after: float) -> list[int]:
    """Requeue running jobs whose heartbeat is older than ``stale_after`` seconds; the next
    :func:`dispatch` sends them again."""
    with sessions.begin() as session:  # one statement: a job claimed meanwhile is not stale
        limit = database_now(session) - timedelta(seconds=stale_after)  # one clock for all (R5)
        return list(session.scalars(
            update(Job)
            .where(Job.status == JobStatus.RUNNING, Job.heartbeat_at < limit)
            .values(status=JobStatus.QUEUED, worker=None, sent_at=None,
                    error="requeued: heartbeat went stale")
            .returning(Job.id)
            .execution_options(synchronize_session=False)
        ))  # fmt: skip


def sibling_cpu(session: Session, name: str, host: str, fresh_after: float) -> float:
    """CPU % that the other live workers of host ``host`` reported for themselves within
    ``fresh_after`` seconds: own work for the load gate of worker ``name`` (issue 15)."""
    since = database_now(session) - timedelta(seconds=fresh_after)
    total = session.scalar(
        select(func.sum(Worker.own_cpu)).where(
            Worker.host_id == host, Worker.name != name, Worker.state != WorkerStatus.STOPPED,
            Worker.heartbeat_at >= since,
        )
    )  # fmt: skip
    return float(total or 0.0)


def record_worker(
    session: Session,
    name: str,
    state: str,
    *,
    host_cpu: float | None = None,
    other_cpu: float | None = None,
    own_cpu: float | None = None,
    host: str | None = None,
    concurrency: int = 1,
) -> bool:
    """Store worker ``name``'s heartbeat: its state, CPU and host, by the database's clock.

    A state that differs from the one stored last (or a worker seen for the first time) is
    also appended to its history (:class:`mentalsim.factory.storage.WorkerState`); a heartbeat that
    changes nothing adds no row. Returns whether a change was recorded. The worker's consumer
    step calls it at every beat and when it stops (``services/worker``).
    """
    now = database_now(session)
    worker = session.get(Worker, name)
    if worker is None:
        worker = Worker(name=name, concurrency=concurrency, started_at=now)
        session.add(worker)
        changed = True
    else:
        changed = worker.state != state
    worker.state, worker.heartbeat_at = state, now
    worker.host_cpu, worker.other_cpu, worker.own_cpu = host_cpu, other_cpu, own_cpu
    worker.host_id = host
    if changed:
        session.add(WorkerState(worker=name, state=state, at=now))
    return changed


def status_summary(
    session: Session, *, stale_after: float, window: float = 600.0
) -> dict[str, Any]:
    """Jobs by state, throughput over the last ``window`` seconds, workers and their states.

    A worker that has not reported for ``stale_after`` seconds (killed, frozen, cut off) is
    ``lost``, whatever it last wrote; a stopped one stays ``stopped``.
    """
    counts = dict.fromkeys(JobStatus, 0)
    for state, n in session.execute(select(Job.status, func.count()).group_by(Job.status)):
        counts[state] = n
    now = database_now(session)
    since = now - timedelta(seconds=window)
    recent = session.scalar(
        select(func.count()).where(Job.status == JobStatus.DONE, Job.finished_at >= since)
    )
    workers = [
        {
            "name": w.name,
            "state": WorkerStatus.LOST
            if w.state != WorkerStatus.STOPPED and age > stale_after
            else w.state,
            "heartbeat_age": age,
            "host_cpu": w.host_cpu,
            "other_cpu": w.other_cpu,
            "own_cpu": w.own_cpu,
            "host_id": w.host_id,
            "concurrency": w.concurrency,
        }
        for w in session.scalars(select(Worker).order_by(Worker.name))
        for age in [(now - w.heartbeat_at).total_seconds()]
    ]
    return {
        "jobs": counts,
        "jobs_per_hour": recent * 3600.0 / window,
        "samples": session.scalar(select(func.count()).select_from(Sample)),
        "workers": workers,
    }
