"""Factory commands of ``mentalsim``: ``up``, ``api``, ``dashboard``, ``worker``, ``enqueue``,
``status``, ``soak`` and ``migrate``."""

from __future__ import annotations

import os
import socket
import sys
import time

from mentalsim.app.cli.options import add_actions, add_campaign_options, campaign_spec
from mentalsim.app.cli.output import print_result
from mentalsim.errors import MentalsimError


def _cmd_up(args) -> int:
    from mentalsim.app.embedded import run_up
    from mentalsim.factory.settings import load_settings
    from mentalsim.repetitions import default_processes

    settings = load_settings()
    return run_up(
        settings,
        workers=args.workers or default_processes(),
        until_done=args.until_done,
        on_start=_enqueue_demo if args.demo else None,
    )


#: The demo's scenes: a seed the shipped champions did not train on (the shipped data sets are
#: seeds 0 and 1), so the gate compares the demo's models with them on scenes new to both.
DEMO_SEED = 5


def _enqueue_demo() -> None:
    """A small trained logistics campaign (Algorithm 4), created only in an empty database:
    9 scenes in batches of 3, so the learning curve gets three points within minutes."""

    from mentalsim.factory.campaigns import create_campaign
    from mentalsim.factory.jobs import CampaignSpec
    from mentalsim.factory.queue import sender
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import Campaign, make_engine, make_sessions

    settings = load_settings()
    engine = make_engine(settings.database_url)
    sessions = make_sessions(engine)
    with sessions() as session:
        empty = session.query(Campaign).count() == 0
    if empty:
        spec = CampaignSpec(
            name="demo", scenario="logistics", object_set=[], variants=2, repetitions=10,
            initial=3, batch=3, max_scenes=9, seed=DEMO_SEED,
        )  # fmt: skip
        create_campaign(sessions, spec, send=sender(settings))
        print("campaign demo: 9 logistics scenes in batches of 3; `mentalsim campaign show demo`")
    engine.dispose()


def _cmd_api(args) -> int:
    from mentalsim.app.embedded import api_command
    from mentalsim.factory.settings import load_settings, missing_api_key

    if problem := missing_api_key(
        load_settings()
    ):  # one line here, not a traceback per uvicorn worker
        raise MentalsimError(problem)
    command = api_command()
    os.execv(command[0], command)  # becomes the uvicorn server
    return 0  # pragma: no cover


def _cmd_dashboard(args) -> int:
    from mentalsim.app.embedded import dashboard_command

    command = dashboard_command()
    os.execv(command[0], command)  # becomes the uvicorn server
    return 0  # pragma: no cover


def _cmd_worker(args) -> int:
    from mentalsim.app.embedded import worker_command
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import migrate
    from mentalsim.repetitions import default_processes

    migrate(load_settings().database_url)
    command = worker_command(args.concurrency or default_processes())
    os.execv(command[0], command)  # becomes the Celery worker: signals go straight to it
    return 0  # pragma: no cover


def _cmd_migrate(args) -> int:
    from sqlalchemy.exc import OperationalError

    from mentalsim.factory.settings import load_settings, redacted
    from mentalsim.factory.storage import migrate

    settings = load_settings()
    deadline = time.monotonic() + args.wait
    while True:  # --wait: a database still starting (a container's) is retried (issue 15)
        try:
            migrate(settings.database_url)
            break
        except OperationalError as error:
            if time.monotonic() >= deadline:
                reason = str(error.orig or error).strip().splitlines()[0]
                raise MentalsimError(
                    f"database {redacted(settings.database_url)} did not answer within "
                    f"{args.wait:g} s (--wait): {reason}"
                ) from None
            time.sleep(1)
    print(f"database {redacted(settings.database_url)} is at the newest schema")
    return 0


def _cmd_enqueue(args) -> int:
    spec = campaign_spec(args, name=args.campaign, object_set=[])
    enqueue_campaign(spec, scenes=args.scenes, scene_files=args.scene)
    return 0


_ENQUEUE_TRIES = 5


def enqueue_campaign(spec, *, scenes: int, scene_files: list[str] | None = None) -> list[int]:
    """Generate ``scenes`` base scenes of campaign ``spec`` (or read ``scene_files``), store
    them with their jobs, and send the job ids; the campaign is created if new."""
    from dataclasses import replace

    from sqlalchemy.exc import IntegrityError

    from mentalsim.errors import ConflictError
    from mentalsim.factory.jobs import (
        enqueue_scenes,
        get_or_create_campaign,
        next_scene_index,
        send_queued,
    )
    from mentalsim.factory.queue import sender
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import make_engine, make_sessions, migrate
    from mentalsim.generation import generate_scenes
    from mentalsim.scenarios import load_scenario
    from mentalsim.scene import load_scene

    settings = load_settings()
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    sessions = make_sessions(engine)
    for attempt in range(_ENQUEUE_TRIES):  # another enqueue may store scenes meanwhile
        with sessions.begin() as session:
            first = next_scene_index(session, spec.name)
        if scene_files:
            groups, first = [[load_scene(path)] for path in scene_files], None
            scenario = groups[0][0].scenario
        else:
            scenario = load_scenario(spec.scenario)
            groups = generate_scenes(scenario, scenes, seed=spec.seed, variants=spec.variants,
                                     types=spec.types, first=first,
                                     progress=sys.stderr.isatty())  # fmt: skip
        object_set = sorted(o.type.name for o in groups[0][0].objects)
        try:
            with sessions.begin() as session:
                campaign = get_or_create_campaign(
                    session, replace(spec, scenario=scenario, object_set=object_set)
                )
                if campaign.scenario != scenario.name or campaign.object_set != object_set:
                    raise MentalsimError(
                        f"campaign {spec.name!r} plans {campaign.scenario} scenes of "
                        f"{campaign.object_set}, not {scenario.name} scenes of {object_set}"
                    )
                job_ids = enqueue_scenes(session, campaign, groups, first=first)
            break
        except (ConflictError, IntegrityError) as error:  # generated for a taken index: again
            if attempt + 1 == _ENQUEUE_TRIES:
                raise ConflictError(
                    f"campaign {spec.name!r} kept growing: enqueue again"
                ) from error
    print(f"campaign {spec.name}: stored {len(job_ids)} jobs ({len(groups)} scenes)")
    if not send_queued(sessions, sender(settings), job_ids):
        print("the broker is down: the jobs stay queued and are sent when a worker runs")
    engine.dispose()
    return job_ids


def _cmd_status(args) -> int:
    from mentalsim.factory.settings import load_settings

    settings = load_settings()
    if args.check_worker:
        return _check_worker(settings.database_url, settings.stale_after)

    from mentalsim.factory.jobs import status_summary
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    migrate(settings.database_url)
    with make_sessions(make_engine(settings.database_url))() as session:
        summary = status_summary(session, stale_after=settings.stale_after)
    return print_result(summary, args.json, _print_status)


def _print_status(summary: dict) -> None:
    jobs = summary["jobs"]
    print("jobs: " + ", ".join(f"{k} {v}" for k, v in jobs.items()))
    print(f"throughput: {summary['jobs_per_hour']:.0f} jobs/h (last 10 min)")
    print(f"samples: {summary['samples']}")
    for w in summary["workers"]:
        cpu = "" if w["other_cpu"] is None else f", other CPU {w['other_cpu']:.0f}%"
        print(f"worker {w['name']}: {w['state']} ({w['heartbeat_age']:.0f} s ago{cpu})")


def _cmd_jobs_requeue(args) -> int:
    from mentalsim.factory.campaigns import find_campaign
    from mentalsim.factory.jobs import requeue_failed
    from mentalsim.factory.settings import load_settings
    from mentalsim.factory.storage import make_engine, make_sessions, migrate

    if not args.failed:
        raise MentalsimError("say which jobs: --failed (the only kind that is requeued by hand)")
    settings = load_settings()
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)
    with make_sessions(engine).begin() as session:
        campaign = find_campaign(session, args.campaign) if args.campaign else None
        count = requeue_failed(session, campaign)
    engine.dispose()
    where = f" of campaign {args.campaign}" if args.campaign else ""
    print(f"requeued {count} failed job(s){where}: a worker sends and runs them "
          "(mentalsim up, or mentalsim worker)")  # fmt: skip
    return 0


def _check_worker(database_url: str, stale_after: float) -> int:
    """The healthcheck of a worker container: a worker of this host reports in time. It runs
    every few seconds in every worker container, so it reads the workers table and nothing
    else: no migration, no domain imports (0.5 s of CPU instead of 3 s)."""
    from sqlalchemy import select

    from mentalsim.factory.storage import (
        Worker,
        WorkerStatus,
        database_now,
        make_engine,
        make_sessions,
    )

    host = socket.gethostname()
    engine = make_engine(database_url)
    with make_sessions(engine)() as session:
        now = database_now(session)
        mine = [
            (w.name, w.state, (now - w.heartbeat_at).total_seconds())
            for w in session.scalars(select(Worker).where(Worker.state != WorkerStatus.STOPPED))
            if w.name.endswith(f"@{host}")
        ]
    engine.dispose()
    alive = [(name, state) for name, state, age in mine if age < stale_after]
    if alive:
        print(f"worker {alive[0][0]}: {alive[0][1]}")
        return 0
    if mine:
        age = min(age for _, _, age in mine)
        print(f"mentalsim: no heartbeat from a worker on {host} for {age:.0f} s", file=sys.stderr)
    else:
        print(f"mentalsim: no worker on {host} has reported", file=sys.stderr)
    return 1


def _cmd_soak(args) -> int:
    from mentalsim.app.soak import run_command

    return run_command(args.minutes, args.seed, args.out, as_json=args.json)


def add_commands(commands, *, positive, scale) -> None:
    """Register the factory subcommands on the ``mentalsim`` parser (``positive``, ``scale``:
    the argument types of the main parser for positive integers and noise scales)."""
    up = commands.add_parser("up", help="run the whole factory on this machine (Ctrl-C stops)")
    up.add_argument("--workers", type=positive, help="worker processes (default: cores)")
    up.add_argument("--until-done", action="store_true", help="stop when no work is left")
    up.add_argument("--demo", action="store_true", help="a small trained campaign if empty")
    up.set_defaults(func=_cmd_up)

    api = commands.add_parser("api", help="serve the API (MENTALSIM_API_HOST, _PORT, _WORKERS)")
    api.set_defaults(func=_cmd_api)

    dashboard = commands.add_parser(
        "dashboard", help="serve the read-only dashboard (MENTALSIM_DASHBOARD_HOST, _PORT)"
    )
    dashboard.set_defaults(func=_cmd_dashboard)

    worker = commands.add_parser("worker", help="run a worker that joins REDIS_URL's pool")
    worker.add_argument("--concurrency", type=positive, help="processes (default: cores)")
    worker.set_defaults(func=_cmd_worker)

    enqueue = commands.add_parser("enqueue", help="generate and queue a campaign's scenes")
    enqueue.add_argument("--campaign", required=True, help="campaign name (created if new)")
    enqueue.add_argument("--scenario", default="logistics", help="scenario of generated scenes")
    enqueue.add_argument("--scenes", type=positive, default=10, help="base scenes to generate")
    add_campaign_options(enqueue)
    enqueue.add_argument("--scene", nargs="+", help="queue these scene files instead")
    enqueue.set_defaults(func=_cmd_enqueue)

    jobs_actions = add_actions(commands, "jobs", "the jobs table: requeue failed jobs")
    again = jobs_actions.add_parser("requeue", help="queue failed jobs again, attempts reset")
    again.add_argument("--failed", action="store_true", help="the failed jobs")
    again.add_argument("--campaign", help="only this campaign's")
    again.set_defaults(func=_cmd_jobs_requeue)

    status = commands.add_parser("status", help="jobs by state, throughput, workers")
    status.add_argument("--json", action="store_true")
    status.add_argument(
        "--check-worker",
        action="store_true",
        help="exit 1 unless a worker on this host reported within MENTALSIM_STALE_AFTER",
    )
    status.set_defaults(func=_cmd_status)

    soak = commands.add_parser(
        "soak", help="a seeded chaos soak of a real factory: faults, then the invariants"
    )
    soak.add_argument("--minutes", required=True, help="length of the fault phase (e.g. 4)")
    soak.add_argument("--seed", type=int, default=0, help="seed of the faults and the scenes")
    soak.add_argument("--out", help="directory of everything it starts (default: a new temp dir)")
    soak.add_argument("--json", action="store_true")
    soak.set_defaults(func=_cmd_soak)

    migrate = commands.add_parser("migrate", help="bring the database to the newest schema")
    migrate.add_argument(
        "--wait", type=scale, default=0, metavar="SECONDS",
        help="retry this long while the database does not answer (default 0: no retry)",
    )  # fmt: skip
    migrate.set_defaults(func=_cmd_migrate)
