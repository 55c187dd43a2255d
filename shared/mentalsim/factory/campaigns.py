"""Trained campaigns: the self-supervised optimisation loop of Algorithm 4 (Section 5).

A trained campaign plans ``initial`` base scenes first (batch 0, paper: 10), then batches of
``batch`` scenes up to ``max_scenes`` (paper: 80), each with ``variants`` variants (5) planned
``repetitions`` times (100); every base scene is a training or a test scene, 2:1
(:func:`mentalsim.factory.training.scene_split`). The trainer calls :func:`tick` periodically:

- **feed**: when no job of the campaign is left queued (the workers have taken them all), the
  next batch is generated and enqueued, so the workers never run dry (lines 9-12);
- **update**: when every job of the lowest batch not evaluated yet is done or failed, the
  classifier is retrained on the batches up to it, evaluated and gated (lines 6-8,
  :func:`mentalsim.factory.training.retrain`); batches are evaluated in order.

Everything the loop needs is in the database (which batches exist, which jobs are finished,
which batches have an evaluation), so a restarted trainer resumes where it stopped.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.errors import ConflictError, MentalsimError, NotFoundError
from mentalsim.factory.jobs import (
    CampaignSpec,
    campaign_params,
    campaign_scenario,
    enqueue_scenes,
    new_campaign,
    send_queued,
    spec_scenario,
)
from mentalsim.factory.storage import (
    Campaign,
    Evaluation,
    Job,
    JobStatus,
    Model,
    Scene,
    Training,
    TrainingStatus,
    Variant,
    campaign_variants,
)
from mentalsim.factory.training import (
    SHIPPED_MIN_TEST_SCENES,
    Outcome,
    Policy,
    retrain,
    scene_split,
)
from mentalsim.scenarios import Scenario

log = logging.getLogger("mentalsim.trainer")

#: Sends job ids to the broker and returns those sent (:func:`mentalsim.factory.queue.sender`);
#: may raise :class:`mentalsim.factory.queue.BrokerUnavailable`.
Send = Callable[[list[int]], list[int]]


class CampaignError(MentalsimError):
    """A trained campaign cannot be created as asked."""


class CampaignExistsError(CampaignError, ConflictError):
    """A campaign of that name exists already (HTTP 409)."""


class UnknownCampaignError(CampaignError, NotFoundError):
    """No campaign has that name, or it has no scene of that index (HTTP 404)."""


def batch_range(params: dict[str, Any], batch: int) -> range:
    """Indices of the base scenes of ``batch`` (0 = the initial scenes)."""
    initial, size, top = int(params["initial"]), int(params["batch"]), int(params["max_scenes"])
    if batch == 0:
        return range(0, initial)
    first = initial + (batch - 1) * size
    return range(min(first, top), min(first + size, top))


def batch_count(params: dict[str, Any]) -> int:
    """Number of batches of a trained campaign."""
    extra = int(params["max_scenes"]) - int(params["initial"])
    return 1 + -(-extra // int(params["batch"]))


def create_campaign(
    sessions: sessionmaker, spec: CampaignSpec, *, send: Send | None, progress: bool = False
) -> Campaign:
    """Create a trained campaign and enqueue its initial scenes (batch 0), in one transaction:
    of two concurrent creates of one name, one stores its batch and the other raises
    :class:`CampaignExistsError`, before or after generating its scenes."""
    if spec.initial is None:
        raise CampaignError("a trained campaign needs its number of initial scenes")
    with sessions() as session:
        _check_name_free(session, spec.name)
    scenario = spec_scenario(spec)
    params = campaign_params(spec, scenario)
    groups, object_set = _generate(scenario, params, batch_range(params, 0), progress)
    spec = replace(spec, object_set=object_set)
    try:
        with sessions.begin() as session:
            _check_name_free(session, spec.name)  # SQLite: this transaction holds the write lock
            campaign = new_campaign(session, spec)  # PostgreSQL: waits for a racing insert
            job_ids = _store_batch(session, campaign, 0, groups)
    except IntegrityError:
        raise CampaignExistsError(f"campaign {spec.name!r} exists already") from None
    _send(sessions, send, job_ids)
    return campaign


def _check_name_free(session: Session, name: str) -> None:
    if session.scalar(select(Campaign.id).where(Campaign.name == name)) is not None:
        raise CampaignExistsError(f"campaign {name!r} exists already")


def _generate(scenario: Scenario, params: dict[str, Any], indices: range, progress: bool):
    """The base scenes ``indices`` of a campaign of ``params`` (:func:`campaign_params`), with
    their variants, and the object set they share."""
    from mentalsim.generation import generate_scenes

    groups = generate_scenes(
        scenario,
        len(indices),
        seed=int(params["seed"]),
        variants=int(params["variants"]),
        types=params.get("types"),
        first=indices.start,
        progress=progress,
    )
    return groups, sorted(o.type.name for o in groups[0][0].objects)


def _store_batch(session: Session, campaign: Campaign, batch: int, groups) -> list[int]:
    seed = int(campaign.params["seed"])
    first = batch_range(campaign.params, batch).start
    splits = [scene_split(seed, first + k) for k in range(len(groups))]
    return enqueue_scenes(session, campaign, groups, splits=splits, batch=batch)


def _send(sessions: sessionmaker, send: Send | None, job_ids: list[int]) -> None:
    if send is not None and job_ids:
        send_queued(sessions, send, job_ids)


def trained_campaigns(session: Session) -> list[Campaign]:
    campaigns = session.scalars(select(Campaign).order_by(Campaign.id)).all()
    return [c for c in campaigns if "initial" in (c.params or {})]


def campaign_state(session: Session, campaign: Campaign) -> dict[str, Any]:
    """Per batch: its jobs by state and whether it is evaluated; the campaign's progress."""
    unfinished = case((Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)), 1), else_=0)
    queued = case((Job.status == JobStatus.QUEUED, 1), else_=0)
    counts = (Scene.batch, func.count(Job.id), func.sum(unfinished), func.sum(queued))
    rows = session.execute(
        campaign_variants(campaign.id, *counts)
        .join(Job, Job.variant_id == Variant.id)
        .group_by(Scene.batch)
    ).all()
    evaluated = set(
        session.scalars(select(Evaluation.batch).where(Evaluation.campaign_id == campaign.id))
    )
    batches = {
        b: {
            "jobs": n,
            "unfinished": int(u or 0),
            "queued": int(q or 0),
            "evaluated": b in evaluated,
        }
        for b, n, u, q in rows
    }
    total = batch_count(campaign.params)
    return {
        "batches": batches,
        "total_batches": total,
        "finished": len(evaluated) >= total,
    }


def tick(
    sessions: sessionmaker,
    *,
    send: Send | None,
    pause: float = 0.0,
    on_training: Callable[[Campaign, int], None] | None = None,
) -> list[str]:
    """One step of the loop over every trained campaign; returns what it did, one line each."""
    events = []
    with sessions() as session:
        campaigns = trained_campaigns(session)
        states = {c.id: campaign_state(session, c) for c in campaigns}
    for campaign in campaigns:
        state = states[campaign.id]
        if state["finished"]:
            continue
        batches = state["batches"]
        pending = [b for b in sorted(batches) if not batches[b]["evaluated"]]
        if pending and batches[pending[0]]["unfinished"] == 0:
            batch = pending[0]
            if on_training is not None:
                on_training(campaign, batch)
            outcome = retrain(sessions, campaign.id, batch, pause=pause)
            if outcome is not None:
                events.append(_describe(campaign, outcome))
        upcoming = max(batches, default=-1) + 1
        if upcoming < state["total_batches"] and not any(b["queued"] for b in batches.values()):
            events.append(_feed(sessions, campaign, upcoming, send))
    return events


def _feed(sessions: sessionmaker, campaign: Campaign, batch: int, send: Send | None) -> str:
    indices = batch_range(campaign.params, batch)
    groups, object_set = _generate(campaign_scenario(campaign), campaign.params, indices, False)
    with sessions.begin() as session:
        fresh = session.get(Campaign, campaign.id)
        known = session.scalar(
            select(func.count()).where(Scene.campaign_id == campaign.id, Scene.batch == batch)
        )
        if known:
            return f"campaign {campaign.name}: batch {batch} was enqueued meanwhile"
        if object_set != sorted(fresh.object_set):
            raise CampaignError(f"campaign {campaign.name}: generated {object_set}")
        job_ids = _store_batch(session, fresh, batch, groups)
    _send(sessions, send, job_ids)
    return (
        f"campaign {campaign.name}: enqueued batch {batch} "
        f"(scenes {indices.start}-{indices.stop - 1}, {len(job_ids)} jobs)"
    )


def _describe(campaign: Campaign, o: Outcome) -> str:
    verdict = (
        (f"promoted v{o.version}" if o.retrained else f"kept v{o.version}")
        if o.promoted
        else "rejected, champion kept"
    )
    median = "-" if o.median is None else f"{o.median:.3f}"
    return (
        f"campaign {campaign.name}: batch {o.batch} trained on {o.training_scenes} scenes in "
        f"{o.seconds:.2f} s, tau_w median {median}: {verdict} ({o.reason})"
    )


def pending_work(session: Session) -> bool:
    """Whether a trained campaign still has batches to plan or to evaluate."""
    return any(not campaign_state(session, c)["finished"] for c in trained_campaigns(session))


def find_campaign(session: Session, campaign_name: str) -> Campaign:
    """The campaign called ``campaign_name``; raises :class:`UnknownCampaignError` if there is
    none."""
    campaign = session.scalar(select(Campaign).where(Campaign.name == campaign_name))
    if campaign is None:
        raise UnknownCampaignError(f"no campaign {campaign_name!r}")
    return campaign


def learning_curve(session: Session, campaign_name: str) -> dict[str, Any]:
    """The campaign's evaluations in batch order: tau_w against the number of training scenes.

    ``retrained`` says whether the evaluated model was fitted after that batch; it is False
    when the training set was the champion's (the champion was scored again) or no model could
    be fitted. ``champion_version`` is the champion the model was compared with, and
    ``champion_shipped`` whether that was a shipped champion (:mod:`mentalsim.factory.shipped`),
    not a campaign's model. ``policy`` is the campaign's training policy
    (:class:`mentalsim.factory.training.Policy`). ``against_shipped`` says whether the campaign's
    models have beaten the shipped champion they were compared with (None if none was).
    """
    campaign = find_campaign(session, campaign_name)
    rows = session.scalars(
        select(Evaluation).where(Evaluation.campaign_id == campaign.id).order_by(Evaluation.batch)
    ).all()
    models = {
        m.version: m
        for m in session.scalars(
            select(Model).where(Model.version.in_({e.model_version for e in rows} - {None}))
        )
    }
    metrics = {v: m.metrics for v, m in models.items() if m.campaign_id == campaign.id}
    fitted = {e.batch: metrics.get(e.model_version, {}).get("batch") == e.batch for e in rows}
    compared = {
        e.batch: (models[e.model_version].parent_version if fitted[e.batch] else e.model_version)
        for e in rows
        if e.model_version in models
    }
    shipped = set(
        session.scalars(
            select(Model.version).where(
                Model.version.in_(set(compared.values()) - {None}), Model.campaign_id.is_(None)
            )
        )
    )
    running = session.scalars(
        select(Training.batch).where(
            Training.campaign_id == campaign.id, Training.status == TrainingStatus.RUNNING
        )
    ).all()
    evaluations = [
        {
            "batch": e.batch,
            "training_scenes": e.training_scenes,
            "test_scenes": e.test_scenes,
            "tau_w_median": e.median,
            "tau_w_q1": e.q1,
            "tau_w_q3": e.q3,
            "champion_tau_w_median": e.champion_median,
            "promoted": e.promoted,
            "retrained": fitted[e.batch],
            "model_version": e.model_version,
            "champion_version": compared.get(e.batch),
            "champion_shipped": compared.get(e.batch) in shipped,
            "seconds": e.seconds,
        }
        for e in rows
    ]
    return {
        "campaign": campaign.name,
        "scenario": campaign.scenario,
        "object_set": campaign.object_set,
        "params": campaign.params,
        "policy": asdict(Policy.of(campaign.params)) if "initial" in campaign.params else None,
        "state": campaign_state(session, campaign) if "initial" in campaign.params else None,
        "trainings_not_finished": list(running),
        "evaluations": evaluations,
        "against_shipped": _against_shipped(evaluations),
    }


def _against_shipped(evaluations: list[dict]) -> dict | None:
    """The shipped champion the campaign's fitted models were compared with: its ``version``,
    how many were ``compared``, the first that ``beaten`` it (batch and version, or None), and
    the test scenes a campaign needs to replace it (:data:`SHIPPED_MIN_TEST_SCENES`)."""
    against = [e for e in evaluations if e["champion_shipped"] and e["retrained"]]
    if not against:
        return None
    beaten = next((e for e in against if e["promoted"]), None)
    return {
        "version": against[0]["champion_version"],
        "compared": len(against),
        "beaten": None if beaten is None else {"batch": beaten["batch"],
                                               "version": beaten["model_version"]},
        "test_scenes": against[-1]["test_scenes"],
        "min_test_scenes": SHIPPED_MIN_TEST_SCENES,
    }  # fmt: skip
