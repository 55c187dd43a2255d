"""Campaigns and jobs: create a trained campaign, read its progress, enqueue scenes, list jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Header, HTTPException, Query
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from mentalsim.errors import ConflictError
from mentalsim.factory import jobs
from mentalsim.factory.campaigns import create_campaign, learning_curve
from mentalsim.factory.jobs import send_queued
from mentalsim.factory.queue import sender
from mentalsim.factory.storage import Campaign, Job, JobStatus
from mentalsim.scene import parse_scene
from mentalsim_api.deps import KeyDep, SessionDep, StateDep
from mentalsim_api.openapi import errors, scene_examples
from mentalsim_api.schemas import (
    CampaignCreate,
    CampaignCreated,
    CampaignSummary,
    JobPublic,
    LearningCurve,
    ScenesEnqueue,
    ScenesQueued,
)

router = APIRouter(tags=["campaigns"])
NO_CAMPAIGN = {404: "no such campaign"}


def _send(state, job_ids: list[int]) -> bool:
    """Send job ids; if the broker is down they stay queued and a worker sends them later."""
    return send_queued(state.sessions, sender(state.settings), job_ids)


@router.post(
    "/v1/campaigns", status_code=201, dependencies=[KeyDep],
    responses=errors(400, 401, 413, 422, 503, own={409: "a campaign of that name exists"}),
)  # fmt: skip
def post_campaign(body: CampaignCreate, state: StateDep) -> CampaignCreated:
    """Create a trained campaign (Algorithm 4) and queue its initial scenes."""
    spec = jobs.campaign_spec(object_set=[], **body.model_dump())
    campaign = create_campaign(state.sessions, spec, send=sender(state.settings))
    return CampaignCreated(
        name=campaign.name, object_set=campaign.object_set, params=campaign.params
    )


@router.get("/v1/campaigns", responses=errors(503))
def get_campaigns(session: SessionDep) -> list[CampaignSummary]:
    """All campaigns, newest first."""
    rows = session.scalars(select(Campaign).order_by(Campaign.id.desc()))
    return [
        CampaignSummary(name=c.name, scenario=c.scenario, object_set=c.object_set) for c in rows
    ]


@router.get("/v1/campaigns/{name}", responses=errors(422, 503, own=NO_CAMPAIGN))
def get_campaign(name: str, session: SessionDep) -> LearningCurve:
    """A campaign's progress per batch and its learning curve (τ_w per evaluation)."""
    if session.scalar(select(Campaign.id).where(Campaign.name == name)) is None:
        raise HTTPException(404, f"no campaign {name!r}")
    return learning_curve(session, name)


@router.post(
    "/v1/campaigns/{name}/scenes", status_code=202, dependencies=[KeyDep],
    responses=errors(400, 401, 413, 422, 503, own=NO_CAMPAIGN | {
        409: "a trained campaign, or an Idempotency-Key used with other scenes"}),
)  # fmt: skip
def post_scenes(
    name: str,
    body: Annotated[
        ScenesEnqueue,
        Body(
            openapi_examples={
                name: {**example, "value": {"scenes": [example["value"]]}}
                for name, example in scene_examples().items()
            }
        ),
    ],  # fmt: skip
    state: StateDep,
    idempotency_key: Annotated[
        str | None,
        Header(
            max_length=200,
            description="a retry with the same key and scenes stores "
            "nothing again and answers the first request's jobs",
        ),
    ] = None,
) -> ScenesQueued:
    """Queue scenes of a planning campaign (one variant each): of its scenario and object set."""
    scenes = [parse_scene(s.to_scene_json()) for s in body.scenes]
    try:
        with state.sessions.begin() as session:
            campaign = session.scalar(select(Campaign).where(Campaign.name == name))
            if campaign is None:
                raise HTTPException(404, f"no campaign {name!r}")
            job_ids, replayed = jobs.post_scenes(session, campaign, scenes, key=idempotency_key)
    except IntegrityError:  # the same key, posted at the same moment: the other one stored it
        raise ConflictError(
            f"Idempotency-Key {idempotency_key!r} is in use by a concurrent request; retry"
        ) from None
    if replayed:  # sent already, unless the broker was down then: a worker sends those
        with state.sessions() as session:
            unsent = session.scalar(
                select(func.count()).where(
                    Job.id.in_(job_ids), Job.status == JobStatus.QUEUED, Job.sent_at.is_(None)
                )
            )
        return ScenesQueued(jobs=job_ids, sent=not unsent, replayed=True)
    return ScenesQueued(jobs=job_ids, sent=_send(state, job_ids), replayed=False)


@router.get("/v1/jobs", responses=errors(422, 503))
def get_jobs(
    session: SessionDep,
    campaign: str | None = None,
    status: JobStatus | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> list[JobPublic]:
    """Jobs, newest first, optionally of one campaign and in one state."""
    query = select(Job).order_by(Job.id.desc()).limit(limit)
    if campaign is not None:
        query = query.join(Campaign, Campaign.id == Job.campaign_id).where(
            Campaign.name == campaign
        )
    if status is not None:
        query = query.where(Job.status == status)
    return [
        JobPublic(id=j.id, status=j.status, attempts=j.attempts, worker=j.worker,
                  seconds=j.seconds, error=j.error)
        for j in session.scalars(query)
    ]  # fmt: skip
