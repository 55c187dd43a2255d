"""The factory at a glance: what the dashboard reads (``services/dashboard``), in one place.

- :func:`best_fit_line` and :func:`learning_curve_fit`: the learning curve of a trained
  campaign (Fig. 14: median τ_w over the test scenes against the number of training scenes)
  with its least-squares line, the trend that tells whether the strategy still improves;
- :func:`campaign_list` and :func:`campaign_scenes`: what the campaign and scene selectors
  offer;
- :func:`registry`: the models with the name of the campaign that trained them;
- :func:`factory_overview`: jobs, throughput, workers and host CPU
  (:func:`mentalsim.factory.status_summary`) plus the broker's queue depth.

Everything here only reads: data flows from the database to the dashboard, never back.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from mentalsim.campaigns import find_campaign, learning_curve
from mentalsim.factory import status_summary
from mentalsim.queue import QUEUE
from mentalsim.storage import Campaign, Evaluation, Job, Sample, Scene, Variant
from mentalsim.training import list_models

_BROKER_TIMEOUT = 1.0  # seconds: a dashboard refresh must not hang on a dead broker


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
    """:func:`mentalsim.campaigns.learning_curve` with its least-squares line under ``fit``.

    Raises :class:`mentalsim.campaigns.CampaignError` for an unknown campaign.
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

    Raises :class:`mentalsim.campaigns.CampaignError` for an unknown campaign.
    """
    campaign = find_campaign(session, campaign_name)
    samples = dict(
        session.execute(
            select(Scene.index, func.count(Sample.id))
            .join(Variant, Variant.scene_id == Scene.id)
            .join(Sample, Sample.variant_id == Variant.id)
            .where(Scene.campaign_id == campaign.id)
            .group_by(Scene.index)
        ).all()
    )
    variants = dict(
        session.execute(
            select(Scene.index, func.count(Variant.id))
            .join(Variant, Variant.scene_id == Scene.id)
            .where(Scene.campaign_id == campaign.id)
            .group_by(Scene.index)
        ).all()
    )
    rows = session.scalars(
        select(Scene).where(Scene.campaign_id == campaign.id).order_by(Scene.index)
    )
    return [
        {
            "scene": s.index,
            "split": s.split,
            "batch": s.batch,
            "variants": variants.get(s.index, 0),
            "samples": samples.get(s.index, 0),
        }
        for s in rows
    ]


def registry(session: Session) -> list[dict[str, Any]]:
    """:func:`mentalsim.training.list_models` (newest first) with each model's campaign name."""
    names = dict(session.execute(select(Campaign.id, Campaign.name)).all())
    return [{**m, "campaign": names.get(m["campaign_id"])} for m in list_models(session)]


def queue_depth(redis_url: str) -> int | None:
    """Messages waiting in the broker's plan queue; ``None`` when the broker does not answer.

    Celery's Redis transport keeps a queue as a Redis list named after it
    (:data:`mentalsim.queue.QUEUE`); taken but unacknowledged messages are not in it.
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
    """:func:`mentalsim.factory.status_summary` plus ``queue_depth`` and the jobs of each
    campaign by state."""
    summary = status_summary(session, stale_after=stale_after, window=window)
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
    }
