"""The trainer's loop: every ``MENTALSIM_HEARTBEAT`` seconds one
:func:`mentalsim.factory.campaigns.tick`.

SIGTERM or SIGINT stop it after the current step; a SIGKILL mid-training loses only that
training run (its ``trainings`` row stays ``running``) and the next start redoes it.
``MENTALSIM_TRAIN_PAUSE`` (seconds, default 0) waits between fitting and storing a model: a
test hook that widens the window in which a kill hits a training run. ``MENTALSIM_ALIVE_FILE``
names a file it touches after every step, failed or not: the compose healthcheck asks that it
be fresh (issue 15).
"""

from __future__ import annotations

import logging
import os
import signal
import threading

from mentalsim.errors import MentalsimError
from mentalsim.factory.campaigns import tick
from mentalsim.factory.queue import sender
from mentalsim.factory.settings import load_settings, redacted
from mentalsim.factory.storage import make_engine, make_sessions, migrate

log = logging.getLogger("mentalsim.trainer")


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    settings = load_settings()
    pause, alive = settings.train_pause, settings.alive_file
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    sessions = make_sessions(engine)
    send = sender(settings)
    stop = threading.Event()
    for number in (signal.SIGTERM, signal.SIGINT):
        signal.signal(number, lambda *_: stop.set())
    log.info("trainer %d: database %s, every %.1f s", os.getpid(), redacted(settings.database_url),
             settings.heartbeat)  # fmt: skip

    def training(campaign, batch):
        log.info("campaign %s: training batch %d", campaign.name, batch)

    while not stop.is_set():
        try:
            for event in tick(sessions, send=send, pause=pause, on_training=training):
                log.info("%s", event)
        except MentalsimError as error:
            log.error("trainer: %s", error)
        except Exception:  # a database hiccup must not end the loop
            log.exception("trainer step failed; retrying")
        if alive:
            alive.touch()
        stop.wait(settings.heartbeat)
    log.info("trainer %d: stopped", os.getpid())
    engine.dispose()
    return 0
