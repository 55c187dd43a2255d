"""The broker side of the factory: one queue of job ids, JSON only.

The worker service (``services/worker``) consumes it; anything that enqueues (the CLI, later
the API and the trainer) produces with :func:`send_jobs`. Configuration lives here once, as
data, so producers and consumers cannot disagree (``docs/facts.md#celery-for-long-tasks``).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager
from functools import partial

from celery import Celery
from kombu.exceptions import OperationalError
from redis.exceptions import RedisError

from mentalsim.errors import MentalsimError
from mentalsim.factory.settings import Settings, redacted


class BrokerUnavailable(MentalsimError):
    """The broker did not take a message."""


QUEUE = "plan"
PLAN_TASK = "mentalsim.plan_job"


def celery_config(settings: Settings) -> dict:
    """Late acknowledgement, prefetch 1, requeue on worker loss, visibility > hard limit, no
    remote control. ``REDIS_URL`` may carry a password (``redis://:PASSWORD@host:6379/0``)."""
    return {
        "broker_url": settings.redis_url,
        "broker_connection_retry_on_startup": True,
        "broker_connection_max_retries": None,  # keep reconnecting while Redis restarts
        "broker_transport_options": {"visibility_timeout": settings.visibility_timeout},
        "task_serializer": "json",
        "accept_content": ["json"],
        "task_ignore_result": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_soft_time_limit": settings.soft_time_limit,
        "task_time_limit": settings.hard_time_limit,
        "task_default_queue": QUEUE,
        "worker_send_task_events": True,
        "worker_hijack_root_logger": False,
        "worker_max_tasks_per_child": 50,
        # no remote control: on a shared Redis, anyone who can write to it could otherwise
        # shut workers down or change their queues; the load gate acts on its own consumer
        "worker_enable_remote_control": False,
    }


def producer(settings: Settings) -> Celery:
    """A Celery app that only sends (no tasks registered)."""
    app = Celery("mentalsim-producer")
    app.conf.update(celery_config(settings))
    return app


def sender(settings: Settings) -> Callable[[list[int]], list[int]]:
    """:func:`send_jobs` through a producer of the broker of ``settings``."""
    return partial(send_jobs, producer(settings))


def send_jobs(app: Celery, job_ids) -> list[int]:
    """Send one message per job id (the id, never the scene); returns the ids sent.

    Raises :class:`BrokerUnavailable` when the broker cannot be reached or refuses the write
    (out of memory, a full disk, a read-only replica after a failover); the ids sent before
    that are in the exception's ``sent`` attribute.
    """
    sent: list[int] = []
    for job_id in job_ids:
        try:
            app.send_task(
                PLAN_TASK, args=[int(job_id)], queue=QUEUE, retry=True,
                retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5},
            )  # fmt: skip
        except (OperationalError, RedisError) as error:
            failure = BrokerUnavailable(
                f"broker {redacted(app.conf.broker_url)} did not take the message: "
                f"{type(error).__name__}: {error}"
            )
            failure.sent = sent
            raise failure from error
        sent.append(int(job_id))
    return sent


#: Compare-and-expire: shorten the lease to ARGV[2] ms only if this holder (ARGV[1]) has it.
_RELEASE = (
    "if redis.call('get', KEYS[1]) == ARGV[1] then "
    "return redis.call('pexpire', KEYS[1], ARGV[2]) else return 0 end"
)


@contextmanager
def lease(client, key: str, holder: str, *, hold: float, rest: float):
    """One holder at a time across the cluster: yields whether ``holder`` got ``key``.

    The lease is taken for ``hold`` seconds, more than its work should take, so a slow round
    (a backlog, a busy database) does not let a second holder in; when the work ends the
    holder keeps it only ``rest`` seconds more, so the next round is one ``rest`` away. A
    holder that dies loses it after ``hold``. ``client`` is a ``redis.Redis``.
    """
    taken = bool(client.set(key, holder, nx=True, px=max(1, int(hold * 1000))))
    try:
        yield taken
    finally:
        if taken:
            client.eval(_RELEASE, 1, key, holder, max(1, int(rest * 1000)))
