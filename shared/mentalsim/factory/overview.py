"""The factory at a glance: what the dashboard reads (``services/dashboard``), in one place.

- :func:`best_fit_line` and :func:`learning_curve_fit`: the learning curve of a trained
  campaign (Fig. 14: median τ_w over the test scenes against the number of training scenes)
  with its least-squares line, the trend that tells whether the strategy still improves;
- :func:`campaign_list` and :func:`campaign_scenes`: what the campaign and scene selectors
  offer;
- :func:`registry`: the models with the name of the campaign that trained them;
- :func:`factory_overview`: jobs, throughput, workers and host CPU
  (:func:`mentalsim.factory.jobs.status_summary`) plus the broker's queue depth, with workers
  stopped or lost for longer than :data:`FOLD_STOPPED_AFTER` marked ``folded``;
- :func:`night_history`: the recent history in 10-minute buckets (plans and jobs finished,
  workers in each state from :class:`mentalsim.factory.storage.WorkerState`), the latest state
  changes, and the failed jobs with their reasons and scenes (issue 17, item 3).

Everything here only reads: data flows from the database to the dashboard, never back.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from mentalsim.factory.campaigns import find_campaign, learning_curve
from mentalsim.factory.jobs import status_summary
from mentalsim.factory.queue import QUEUE
from mentalsim.factory.registry import list_models
from mentalsim.factory.storage import (
    Campaign,
    Evaluation,
    Job,
    JobStatus,
    Sample,
    Scene,
    Variant,
    Worker,
    WorkerState,
    WorkerStatus,
    campaign_variants,
    database_now,
)

_BROKER_TIMEOUT = 1.0  # seconds: a dashboard refresh must not hang on a dead broker
#: Seconds after its last heartbeat that a stopped or lost worker is folded away in the
#: dashboard's worker list (one hour: last night's restarts no longer crowd the list).
FOLD_STOPPED_AFTER = 3600.0
#: The history's bucket, in seconds, and how far back it goes by default, in hours.
HISTORY_BUCKET = 600
HISTORY_HOURS = 24
#: The states drawn in the workers' history: a worker is in one of them between two changes;
#: ``lost`` is derived (no heartbeat for ``stale_after`` seconds), never stored.
HISTORY_STATES = (
    WorkerStatus.WORKING,
    WorkerStatus.PAUSED_LOAD,
    WorkerStatus.OUTSIDE_WINDOW,
    WorkerStatus.STARTING,
    WorkerStatus.LOST,
)
#: The most state changes and failed jobs the history lists (newest first).
HISTORY_ROWS = 200


def best_fit_line(xs: Sequence[float], ys: Sequence[float | None]) -> dict[str, float] | None:
    """The least-squares line ``y = slope * x + intercept`` through the points with a y.

    Parameters
    ----------
    xs : sequence of float of shape (n_points,)
        Number of training scenes of each evaluation.
    ys : sequence of float or None of shape (n_points,)
        Median τ_w of each evaluation; ``None`` (no test scene could be scored) is left out.

    Returns
    -------
    dict with ``slope``, ``intercept`` and the line's ends ``x0, y0, x1, y1`` over the range
    of ``xs``; ``None`` while fewer than two distinct x have a y (no line is defined).
    """
    points = [(float(x), float(y)) for x, y in zip(xs, ys, strict=True) if y is not None]
    x = np.array([p[0] for p in points])
    y = np.array([p[1] for p in points])
    if len(np.unique(x)) < 2:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    x0, x1 = float(x.min()), float(x.max())
    return {
        "slope": float(slope),
        "intercept": float(intercept),
        "x0": x0,
        "y0": float(slope * x0 + intercept),
        "x1": x1,
        "y1": float(slope * x1 + intercept),
    }


def learning_curve_fit(session: Session, campaign_name: str) -> dict[str, Any]:
    """:func:`mentalsim.factory.campaigns.learning_curve` with its least-squares line under ``fit``.

    Raises :class:`mentalsim.factory.campaigns.CampaignError` for an unknown campaign.
    """
    curve = learning_curve(session, campaign_name)
    points = curve["evaluations"]
    curve["fit"] = best_fit_line(
        [e["training_scenes"] for e in points], [e["tau_w_median"] for e in points]
    )
    return curve


def campaign_list(session: Session) -> list[dict[str, Any]]:
    """Every campaign, newest first, with its number of scenes and evaluations."""
    scenes = dict(
        session.execute(select(Scene.campaign_id, func.count()).group_by(Scene.campaign_id)).all()
    )
    evaluations = dict(
        session.execute(
            select(Evaluation.campaign_id, func.count()).group_by(Evaluation.campaign_id)
        ).all()
    )
    return [
        {
            "name": c.name,
            "scenario": c.scenario,
            "object_set": c.object_set,
            "trained": "initial" in (c.params or {}),
            "scenes": scenes.get(c.id, 0),
            "evaluations": evaluations.get(c.id, 0),
        }
        for c in session.scalars(select(Campaign).order_by(Campaign.id.desc()))
    ]


def campaign_scenes(session: Session, campaign_name: str) -> list[dict[str, Any]]:
    """A campaign's base scenes in index order: split, batch, variants and stored samples.

    Raises :class:`mentalsim.factory.campaigns.CampaignError` for an unknown campaign.
    """
    campaign = find_campaign(session, campaign_name)
    counts = {
        index: (variants, samples)
        for index, variants, samples in session.execute(
            campaign_variants(
                campaign.id, Scene.index, func.count(Variant.id.distinct()), func.count(Sample.id)
            )
            .outerjoin(Sample, Sample.variant_id == Variant.id)
            .group_by(Scene.index)
        )
    }
    rows = session.scalars(
        select(Scene).where(Scene.campaign_id == campaign.id).order_by(Scene.index)
    )
    return [
        {
            "scene": s.index,
            "split": s.split,
            "batch": s.batch,
            "variants": counts.get(s.index, (0, 0))[0],
            "samples": counts.get(s.index, (0, 0))[1],
        }
        for s in rows
    ]


def registry(session: Session) -> list[dict[str, Any]]:
    """:func:`mentalsim.factory.registry.list_models` (newest first) with each model's campaign
    name."""
    names = dict(session.execute(select(Campaign.id, Campaign.name)).all())
    return [{**m, "campaign": names.get(m["campaign_id"])} for m in list_models(session)]


def queue_depth(redis_url: str) -> int | None:
    """Messages waiting in the broker's plan queue; ``None`` when the broker does not answer.

    Celery's Redis transport keeps a queue as a Redis list named after it
    (:data:`mentalsim.factory.queue.QUEUE`); taken but unacknowledged messages are not in it.
    """
    import redis

    try:
        client = redis.Redis.from_url(
            redis_url, socket_timeout=_BROKER_TIMEOUT, socket_connect_timeout=_BROKER_TIMEOUT
        )
        try:
            return int(client.llen(QUEUE))
        finally:
            client.close()
    except redis.RedisError:
        return None


def factory_overview(
    session: Session, redis_url: str, *, stale_after: float, window: float = 600.0
) -> dict:
    """:func:`mentalsim.factory.jobs.status_summary` plus ``queue_depth`` and the jobs of each
    campaign by state."""
    summary = status_summary(session, stale_after=stale_after, window=window)
    for worker in summary["workers"]:
        worker["folded"] = (
            worker["state"] in (WorkerStatus.STOPPED, WorkerStatus.LOST)
            and worker["heartbeat_age"] > FOLD_STOPPED_AFTER
        )
    per_campaign: dict[str, dict[str, int]] = {}
    for name, state, n in session.execute(
        select(Campaign.name, Job.status, func.count())
        .join(Job, Job.campaign_id == Campaign.id)
        .group_by(Campaign.name, Job.status)
    ):
        per_campaign.setdefault(name, {})[state] = n
    return {
        **summary,
        "window_seconds": window,
        "queue_depth": queue_depth(redis_url),
        "campaigns": per_campaign,
        "fold_after_seconds": FOLD_STOPPED_AFTER,
    }


def _bucket_of(moment: datetime, start: datetime, bucket: int) -> int:
    return int((moment - start).total_seconds() // bucket)


def night_history(
    session: Session,
    *,
    stale_after: float,
    hours: float = HISTORY_HOURS,
    bucket: int = HISTORY_BUCKET,
    now: datetime | None = None,
) -> dict[str, Any]:
    """What the factory did over the last ``hours``, in buckets of ``bucket`` seconds.

    Buckets are aligned to multiples of ``bucket`` since the epoch (UTC, the database's
    clock), the last one holding ``now``. Per bucket:

    - ``throughput``: ``plans`` (samples stored by the jobs that finished in it), ``done`` and
      ``failed`` (jobs finished in it);
    - ``workers``: per state of :data:`HISTORY_STATES`, the mean number of workers in that state
      over the bucket (time-weighted: a worker paused for 5 of 10 minutes counts 0.5; the
      bucket holding ``now``: over its time so far). A worker
      is in the state of its last change (:class:`mentalsim.factory.storage.WorkerState`) until its
      next; after its last heartbeat plus ``stale_after`` it counts as ``lost`` unless stopped.

    Also ``changes``: the latest :data:`HISTORY_ROWS` state changes in the range, newest first;
    ``failed``: the latest failed jobs (any time) with their reason, campaign and scene index
    (the replay's ``campaign`` and ``scene_index``), and ``failed_total``. Times are ISO 8601 UTC.
    """
    now = now or database_now(session)
    epoch = datetime(1970, 1, 1)
    last = epoch + timedelta(seconds=(now - epoch).total_seconds() // bucket * bucket)
    count = max(1, int(hours * 3600 // bucket))
    start = last - timedelta(seconds=(count - 1) * bucket)
    starts = [start + timedelta(seconds=i * bucket) for i in range(count)]
    return {
        "now": now.isoformat() + "Z",
        "bucket_seconds": bucket,
        "buckets": [s.isoformat() + "Z" for s in starts],
        "throughput": _throughput(session, starts, bucket),
        "workers": _workers_per_state(session, starts, bucket, now, stale_after),
        "changes": _recent_changes(session, start),
        "failed": _failed_jobs(session),
        "failed_total": session.scalar(
            select(func.count()).select_from(Job).where(Job.status == JobStatus.FAILED)
        ),
    }


def _throughput(session: Session, starts: list[datetime], bucket: int) -> dict[str, list[int]]:
    """Per bucket: the samples stored by the jobs that finished in it, and those jobs, done
    and failed."""
    start, count = starts[0], len(starts)
    plans, done, failed = [0] * count, [0] * count, [0] * count
    for status, finished, samples in session.execute(
        select(Job.status, Job.finished_at, func.count(Sample.id))
        .outerjoin(Sample, Sample.job_id == Job.id)
        .where(Job.status.in_((JobStatus.DONE, JobStatus.FAILED)), Job.finished_at >= start)
        .group_by(Job.id, Job.status, Job.finished_at)
    ):
        i = _bucket_of(finished, start, bucket)
        if not 0 <= i < count:
            continue
        (done if status == JobStatus.DONE else failed)[i] += 1
        plans[i] += samples if status == JobStatus.DONE else 0
    return {"plans": plans, "done": done, "failed": failed}


def _workers_per_state(
    session: Session, starts: list[datetime], bucket: int, now: datetime, stale_after: float
) -> dict[str, list[float]]:
    """Per state of :data:`HISTORY_STATES` and bucket, the time-weighted mean number of
    workers in it (see :func:`night_history`)."""
    start, count, last = starts[0], len(starts), starts[-1]
    workers = {state: [0.0] * count for state in HISTORY_STATES}
    end = last + timedelta(seconds=bucket)
    elapsed = max((now - last).total_seconds(), 1e-6)  # of the bucket holding now, so far

    def spend(state: str, since: datetime, until: datetime) -> None:
        if state not in workers:
            return  # stopped: not drawn
        since, until = max(since, start), min(until, now, end)
        while since < until:
            i = _bucket_of(since, start, bucket)
            edge = min(until, starts[i] + timedelta(seconds=bucket))
            workers[state][i] += (edge - since).total_seconds() / (
                elapsed if i == count - 1 else bucket
            )
            since = edge

    heartbeats = dict(session.execute(select(Worker.name, Worker.heartbeat_at)).all())
    for name in sorted(heartbeats):
        marks = _state_marks(session, name, start)
        for (at, state), nxt in zip(marks, [*marks[1:], (None, None)], strict=True):
            if nxt[0] is not None:
                spend(state, at, nxt[0])
                continue
            silent = heartbeats[name] + timedelta(seconds=stale_after)
            if state != WorkerStatus.STOPPED and silent < now:
                spend(state, at, silent)
                spend(WorkerStatus.LOST, max(at, silent), now)
            else:
                spend(state, at, now)
    return workers


def _state_marks(session: Session, name: str, start: datetime) -> list[tuple[datetime, str]]:
    """Worker ``name``'s (time, state) changes from ``start`` on, led by the state it was in
    when the range began."""
    before = session.scalar(
        select(WorkerState.state)
        .where(WorkerState.worker == name, WorkerState.at < start)
        .order_by(WorkerState.at.desc(), WorkerState.id.desc())
        .limit(1)
    )
    marks = [(start, before)] if before is not None else []
    return marks + list(session.execute(
        select(WorkerState.at, WorkerState.state)
        .where(WorkerState.worker == name, WorkerState.at >= start)
        .order_by(WorkerState.at, WorkerState.id)
    ).all())  # fmt: skip


def _recent_changes(session: Session, start: datetime) -> list[dict[str, Any]]:
    """The latest :data:`HISTORY_ROWS` state changes from ``start`` on, newest first."""
    return [
        {"worker": w, "state": state, "at": at.isoformat() + "Z"}
        for w, state, at in session.execute(
            select(WorkerState.worker, WorkerState.state, WorkerState.at)
            .where(WorkerState.at >= start)
            .order_by(WorkerState.at.desc(), WorkerState.id.desc())
            .limit(HISTORY_ROWS)
        )
    ]


def _failed_jobs(session: Session) -> list[dict[str, Any]]:
    """The latest :data:`HISTORY_ROWS` failed jobs, any time, with reason, campaign and scene."""
    return [
        {
            "job": job_id,
            "campaign": campaign,
            "scene": index,
            "variant": variant,
            "attempts": attempts,
            "error": error,
            "finished_at": None if finished is None else finished.isoformat() + "Z",
        }
        for job_id, campaign, index, variant, attempts, error, finished in session.execute(
            select(
                Job.id,
                Campaign.name,
                Scene.index,
                Variant.variant,
                Job.attempts,
                Job.error,
                Job.finished_at,
            )  # fmt: skip
            .join(Campaign, Campaign.id == Job.campaign_id)
            .join(Variant, Variant.id == Job.variant_id)
            .join(Scene, Scene.id == Variant.scene_id)
            .where(Job.status == JobStatus.FAILED)
            .order_by(Job.finished_at.desc(), Job.id.desc())
            .limit(HISTORY_ROWS)
        )
    ]
