"""``GET /metrics`` (issue 15): the API's request counters and latencies summed over every
uvicorn worker, and the factory's figures read from the database at each scrape.

With ``PROMETHEUS_MULTIPROC_DIR`` set (``python -m mentalsim_api`` sets it to a fresh
``$MENTALSIM_VAR/metrics`` when it is not), each worker process writes its samples to files
there and a scrape, whichever worker answers it, adds them up (prometheus_client's
multiprocess mode); without it (an app in a test client) the process's own registry answers.
"""

from __future__ import annotations

import logging
import os

from prometheus_client import REGISTRY, CollectorRegistry, generate_latest, multiprocess
from prometheus_client.core import GaugeMetricFamily
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from mentalsim.factory.overview import factory_overview
from mentalsim.factory.storage import Model, ModelStatus, WorkerStatus

log = logging.getLogger("mentalsim.api")
MULTIPROC_DIR = "PROMETHEUS_MULTIPROC_DIR"  # set by python -m mentalsim_api


class FactoryCollector:
    """Jobs by state, the broker's queue depth, workers by state, plans per hour and each
    champion's tau_w (Eq. 4.10), from the database and the broker at each scrape."""

    def __init__(self, state):
        self.state = state

    def collect(self):
        settings = self.state.settings
        up = GaugeMetricFamily("mentalsim_factory_up", "1: the database answered this scrape")
        try:
            with self.state.sessions() as session:
                overview = factory_overview(
                    session, settings.redis_url, stale_after=settings.stale_after, window=3600.0
                )
                champions = session.execute(
                    select(Model.object_set, Model.metrics).where(
                        Model.status == ModelStatus.CHAMPION
                    )
                ).all()
        except SQLAlchemyError as error:
            log.warning("metrics: the database did not answer: %s", error)
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        jobs = GaugeMetricFamily("mentalsim_jobs", "factory jobs by state", labels=["state"])
        for name, count in overview["jobs"].items():
            jobs.add_metric([name], count)
        yield jobs
        if overview["queue_depth"] is not None:
            yield GaugeMetricFamily(
                "mentalsim_queue_depth", "messages waiting in the broker's plan queue",
                value=overview["queue_depth"],
            )  # fmt: skip
        workers = GaugeMetricFamily("mentalsim_workers", "workers by state", labels=["state"])
        for name in (s for s in WorkerStatus if s != WorkerStatus.STARTING):
            workers.add_metric([name], sum(w["state"] == name for w in overview["workers"]))
        yield workers
        yield GaugeMetricFamily(
            "mentalsim_plans_per_hour", "scenes planned (jobs done) in the last hour",
            value=overview["jobs_per_hour"],
        )  # fmt: skip
        tau_w = GaugeMetricFamily(
            "mentalsim_champion_tau_w",
            "the champion's median tau_w: on its test scenes (test), else cross-validated (cv)",
            labels=["object_set", "measure"],
        )
        for object_set, metrics in champions:
            if metrics.get("tau_w_median") is not None:
                tau_w.add_metric([object_set, "test"], metrics["tau_w_median"])
            elif metrics.get("cv_tau_w_median") is not None:
                tau_w.add_metric([object_set, "cv"], metrics["cv_tau_w_median"])
        yield tau_w


def exposition(state) -> bytes:
    """The Prometheus text of the API's own metrics (of every worker) and the factory's."""
    if os.environ.get(MULTIPROC_DIR):
        own = CollectorRegistry()
        multiprocess.MultiProcessCollector(own)
    else:
        own = REGISTRY
    factory = CollectorRegistry()
    factory.register(FactoryCollector(state))
    return generate_latest(own) + generate_latest(factory)
