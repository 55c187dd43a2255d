"""The Celery application of the worker service: configuration only."""

from __future__ import annotations

from celery import Celery

from mentalsim.factory.queue import celery_config
from mentalsim.factory.settings import load_settings

settings = load_settings()
app = Celery("mentalsim", include=["mentalsim_worker.tasks"])
app.conf.update(celery_config(settings))

from mentalsim_worker.steps import FactoryStep  # noqa: E402  (the step imports nothing of app)

app.steps["consumer"].add(FactoryStep)
