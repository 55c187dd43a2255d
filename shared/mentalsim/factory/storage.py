"""Storage of the data factory (Section 5): campaigns, scenes, jobs, samples, features, workers.

SQLAlchemy 2 with Alembic migrations (``mentalsim/factory/migrations``). SQLite is the embedded
default: several worker processes write to it, so every connection runs in WAL mode with a busy
timeout and every transaction starts with ``BEGIN IMMEDIATE`` (plain transactions lost updates or
raised "database is locked": ``docs/facts.md#sqlite-with-several-writer-processes``). PostgreSQL
(psycopg 3) serves a cluster. Engines must be created after a fork, never before.

The jobs table is the source of truth for the state of the work; the broker only carries job
ids. Samples are unique per (variant, repetition), so storing a retried job's result twice
changes nothing.
"""

from __future__ import annotations

from contextlib import contextmanager
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Select,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    select,
    text,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import (
    DeclarativeBase,
    Mapped,
    Session,
    mapped_column,
    relationship,
    sessionmaker,
)
from sqlalchemy.sql.expression import FunctionElement


def utcnow() -> datetime:
    """This host's clock in UTC (naive): for records, never for liveness (:func:`db_utcnow`)."""
    return datetime.now(UTC).replace(tzinfo=None)


class db_utcnow(FunctionElement):  # noqa: N801 - used like a SQL function
    """The database's clock in UTC (naive, microseconds), as a SQL expression.

    Every heartbeat and every staleness comparison of the factory uses it: hosts whose clocks
    disagree, or a clock stepped by NTP, then cannot reap live jobs or hide dead ones. SQLite:
    ``strftime`` of ``'now'`` with milliseconds (SQLAlchemy's microseconds format); PostgreSQL:
    the statement's timestamp at UTC.
    """

    type = DateTime()
    inherit_cache = True


@compiles(db_utcnow, "sqlite")
def _sqlite_utcnow(element, compiler, **kw) -> str:
    return "strftime('%Y-%m-%d %H:%M:%f000', 'now')"


@compiles(db_utcnow)
def _utcnow(element, compiler, **kw) -> str:
    return "timezone('utc', statement_timestamp())"


def database_now(session: Session) -> datetime:
    """:func:`db_utcnow` read once: the database's clock for comparisons made in Python."""
    return session.scalar(select(db_utcnow()))


class Base(DeclarativeBase):
    """A column's type follows its annotation; ``float`` is the migrations' ``FLOAT``, not
    SQLAlchemy 2's default ``DOUBLE``."""

    type_annotation_map = {dict: JSON, list: JSON, float: Float}


class Campaign(Base):
    """A scenario, an object set and how its scenes are generated and planned."""

    __tablename__ = "campaigns"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    scenario: Mapped[str] = mapped_column(String(200))
    object_set: Mapped[list]
    params: Mapped[dict]  # variants, repetitions, seed, noise, ...
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    scenes: Mapped[list[Scene]] = relationship(back_populates="campaign")


class Scene(Base):
    """A base scene of a campaign; its variants are what gets planned."""

    __tablename__ = "scenes"
    __table_args__ = (UniqueConstraint("campaign_id", "index"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"), index=True)
    index: Mapped[int]
    split: Mapped[str] = mapped_column(String(10), default="train")  # train | test
    batch: Mapped[int] = mapped_column(default=0)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    campaign: Mapped[Campaign] = relationship(back_populates="scenes")
    variants: Mapped[list[Variant]] = relationship(back_populates="scene")


class Variant(Base):
    """One noisy variant of a base scene: the poses that are planned (Section 2.2).

    Variant 0 is the base scene itself (:func:`mentalsim.generation.generate_scene`); each
    variant is planned by one :class:`Job`, with all its repetitions.
    """

    __tablename__ = "variants"
    __table_args__ = (UniqueConstraint("scene_id", "variant"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    scene_id: Mapped[int] = mapped_column(ForeignKey("scenes.id"), index=True)
    variant: Mapped[int]
    scene_json: Mapped[dict]
    scene: Mapped[Scene] = relationship(back_populates="variants")


class JobStatus(StrEnum):
    """Where a job is (``jobs.status``); ``sent_at`` tells whether a queued one has a message."""

    QUEUED = "queued"  # waiting for a worker, with or without a message on the broker
    RUNNING = "running"  # claimed by a worker, which heartbeats it
    DONE = "done"  # its samples and features are stored
    FAILED = "failed"  # given up, its reason in ``error``


class Job(Base):
    """Planning one variant with all its repetitions: the unit of work of a worker."""

    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(primary_key=True)
    variant_id: Mapped[int] = mapped_column(ForeignKey("variants.id"), unique=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"), index=True)
    status: Mapped[str] = mapped_column(String(10), default=JobStatus.QUEUED, index=True)
    attempts: Mapped[int] = mapped_column(default=0)
    worker: Mapped[str | None] = mapped_column(String(200))
    heartbeat_at: Mapped[datetime | None]
    queued_at: Mapped[datetime] = mapped_column(default=utcnow)
    sent_at: Mapped[datetime | None]  # message handed to the broker
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None] = mapped_column(index=True)  # the history
    seconds: Mapped[float | None]  # planning time of the last attempt
    error: Mapped[str | None] = mapped_column(Text)


class Sample(Base):
    """One planning repetition of a variant: the sequence and what the search saw (Table 2)."""

    __tablename__ = "samples"
    __table_args__ = (UniqueConstraint("variant_id", "repetition"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    variant_id: Mapped[int] = mapped_column(ForeignKey("variants.id"), index=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"), index=True)
    repetition: Mapped[int]
    sequence: Mapped[list | None]  # object ids, first removed first
    cost: Mapped[float | None]
    node_costs: Mapped[list]
    second_cost: Mapped[float | None]
    second_node_costs: Mapped[list]
    pruned: Mapped[dict]
    total_nodes: Mapped[int]
    simulated_nodes: Mapped[int]
    significant_nodes: Mapped[int]
    relaxed: Mapped[bool] = mapped_column(default=False)
    lost: Mapped[list | None]  # objects that fell out (relaxed plans)
    seconds: Mapped[float]
    rejected: Mapped[bool] = mapped_column(default=False)  # set by the trainer


class Features(Base):
    """The scene features of a variant (Table 1), in the canonical label order."""

    __tablename__ = "features"
    variant_id: Mapped[int] = mapped_column(ForeignKey("variants.id"), primary_key=True)
    labels: Mapped[list]  # object ids in label order
    names: Mapped[list]
    values: Mapped[list]
    # [a][b]: how much more damage than the best the cheapest order removing label a before
    # label b does, from the nominal exhaustive search (PlanResult.pair_regret); None: not known
    pair_regret: Mapped[list | None]


class WorkerStatus(StrEnum):
    """What a worker is doing (``workers.state``, ``worker_states.state``)."""

    STARTING = "starting"  # the column's default: every heartbeat writes one of the others
    WORKING = "working"  # consuming the queue
    PAUSED_LOAD = "paused_load"  # not consuming: other work keeps the host's CPU busy
    OUTSIDE_WINDOW = "outside_window"  # not consuming: outside MENTALSIM_WINDOW
    STOPPED = "stopped"  # its consumer stopped: shut down, or reconnecting to the broker
    LOST = "lost"  # reported, never stored: silent for longer than MENTALSIM_STALE_AFTER


class Worker(Base):
    """A worker's last heartbeat and state (working, paused for load, outside the window)."""

    __tablename__ = "workers"
    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    state: Mapped[str] = mapped_column(String(20), default=WorkerStatus.STARTING)
    heartbeat_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    host_cpu: Mapped[float | None]  # percent, all processes
    other_cpu: Mapped[float | None]  # percent, without the host's workers
    own_cpu: Mapped[float | None]  # percent, this worker's process tree
    # the machine it runs on (load_gate.host_id): workers of one host count each other as own
    host_id: Mapped[str | None] = mapped_column(String(64), index=True)
    concurrency: Mapped[int] = mapped_column(default=1)


class WorkerState(Base):
    """One state change of a worker (the workers' history, issue 17): what it became and when,
    by the database's clock. Written by the worker only when its state changes
    (:func:`mentalsim.factory.jobs.record_worker`), never per heartbeat."""

    __tablename__ = "worker_states"
    __table_args__ = (Index("ix_worker_states_worker_at", "worker", "at"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    worker: Mapped[str] = mapped_column(String(200))
    state: Mapped[str] = mapped_column(String(20))  # a WorkerStatus
    at: Mapped[datetime] = mapped_column(index=True)


class ModelStatus(StrEnum):
    """A model's fate in the registry (``models.status``, ``model_events.status``)."""

    CHAMPION = "champion"  # what the services predict with: at most one per object set
    REJECTED = "rejected"  # not promoted: the gate, or a pinned or shipped champion, held
    RETIRED = "retired"  # a former champion, replaced or rolled back


class Model(Base):
    """A trained label ranker of an object set (the registry): its JSON, metrics and fate.

    At most one model per object set is the ``champion`` (a partial unique index holds two
    trainers racing for a new object set to it); the trainer and ``mentalsim model rollback``
    flip statuses in one transaction, so readers always find exactly one.
    """

    __tablename__ = "models"
    __table_args__ = (
        Index(
            "uq_models_one_champion",
            "object_set",
            unique=True,
            sqlite_where=text(f"status = '{ModelStatus.CHAMPION}'"),
            postgresql_where=text(f"status = '{ModelStatus.CHAMPION}'"),
        ),
    )
    version: Mapped[int] = mapped_column(primary_key=True)
    object_set: Mapped[str] = mapped_column(String(400), index=True)  # scene.object_set_key
    campaign_id: Mapped[int | None] = mapped_column(ForeignKey("campaigns.id"), index=True)
    status: Mapped[str] = mapped_column(String(10), index=True)  # a ModelStatus
    reason: Mapped[str] = mapped_column(Text, default="")
    parent_version: Mapped[int | None]  # the champion it challenged
    training_scenes: Mapped[int]
    metrics: Mapped[dict]
    model: Mapped[dict]  # PairwiseRanker.to_dict()
    pinned: Mapped[bool] = mapped_column(default=False)  # chosen by hand: kept
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ModelEvent(Base):
    """One status change of a model (the registry's history): what it became, why, by whom."""

    __tablename__ = "model_events"
    id: Mapped[int] = mapped_column(primary_key=True)
    version: Mapped[int] = mapped_column(ForeignKey("models.version"), index=True)
    status: Mapped[str] = mapped_column(String(10))  # the ModelStatus it had then
    reason: Mapped[str] = mapped_column(Text)
    actor: Mapped[str] = mapped_column(String(200))  # trainer host:pid, api, cli user@host
    at: Mapped[datetime] = mapped_column(default=utcnow)


class Evaluation(Base):
    """One retrain + evaluation after a batch: a point of the learning curve (Section 6.2.7).

    The learning curve (Fig. 14) plots ``median`` against ``training_scenes``, a point a batch.
    """

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("campaign_id", "batch"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"), index=True)
    batch: Mapped[int]
    model_version: Mapped[int | None] = mapped_column(ForeignKey("models.version"))
    training_scenes: Mapped[int]
    test_scenes: Mapped[int]
    median: Mapped[float | None]  # tau_w over the test scenes
    q1: Mapped[float | None]
    q3: Mapped[float | None]
    champion_median: Mapped[float | None]  # the old champion, same tests
    per_scene: Mapped[list]  # [{"scene": index, "tau_w": value}, ...]
    promoted: Mapped[bool]
    seconds: Mapped[float]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TrainingStatus(StrEnum):
    """How a training run went (``trainings.status``)."""

    RUNNING = "running"  # under way, or its trainer died mid-training
    DONE = "done"  # its evaluation is recorded
    FAILED = "failed"  # ended by an error, its reason in ``error``


class Training(Base):
    """A training run as it happens: written when it starts, finished in the transaction that
    records its evaluation. A row left ``running`` is a trainer that died mid-training."""

    __tablename__ = "trainings"
    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"), index=True)
    batch: Mapped[int]
    status: Mapped[str] = mapped_column(String(10), default=TrainingStatus.RUNNING)
    trainer: Mapped[str] = mapped_column(String(200))  # host:pid
    error: Mapped[str | None] = mapped_column(Text)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[datetime | None]


class ScenePost(Base):
    """A ``POST /v1/campaigns/{name}/scenes`` that carried an ``Idempotency-Key``: the jobs it
    created, so that a retry of the same request creates nothing again."""

    __tablename__ = "scene_posts"
    __table_args__ = (UniqueConstraint("campaign_id", "key"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"))
    key: Mapped[str] = mapped_column(String(200))
    digest: Mapped[str] = mapped_column(String(64))  # sha256 of the request's scenes
    job_ids: Mapped[list]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


def campaign_variants(campaign_id: int, *columns) -> Select:
    """``select(*columns)`` from the scenes of a campaign joined with their variants."""
    return (
        select(*columns)
        .join_from(Scene, Variant, Variant.scene_id == Scene.id)
        .where(Scene.campaign_id == campaign_id)
    )


def _sqlite_pragmas(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _connect(dbapi_connection, _record):
        dbapi_connection.isolation_level = None  # let SQLAlchemy emit BEGIN itself
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA busy_timeout=30000")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(connection):
        if connection.get_execution_options().get(_READ_ONLY):
            connection.exec_driver_sql("BEGIN")  # a reader in WAL mode takes no lock
        else:
            connection.exec_driver_sql("BEGIN IMMEDIATE")  # a writer waits for the lock up front


_READ_ONLY = "mentalsim_read_only"


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and, for the transactions of
    ``sessions.begin()``, ``BEGIN IMMEDIATE`` (:func:`make_sessions`)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[-1]
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": 30})
        _sqlite_pragmas(engine)
        return engine
    return create_engine(url, pool_pre_ping=True)


def make_sessions(engine: Engine) -> sessionmaker:
    """Sessions of ``engine``: ``sessions()`` to read, ``sessions.begin()`` to write.

    On SQLite a writer's transaction takes the write lock when it begins (``BEGIN
    IMMEDIATE``: it waits its turn instead of failing half-way), and a reader's takes none, so
    a long read (the dashboard, the trainer loading a campaign) never holds up a worker's
    heartbeat or store. Writes therefore belong in ``sessions.begin()``.
    """
    if engine.dialect.name != "sqlite":
        return sessionmaker(engine, expire_on_commit=False)
    return _SQLiteSessions(engine)


def reader(engine: Engine) -> Engine:
    """``engine`` for reads only: on SQLite its transactions begin with a plain ``BEGIN``,
    which takes no lock in WAL mode, so a reader never waits for a writer nor holds one up."""
    return engine.execution_options(**{_READ_ONLY: True})


class _SQLiteSessions(sessionmaker):
    def __init__(self, engine: Engine):
        super().__init__(reader(engine), expire_on_commit=False)
        self.writer = engine

    @contextmanager
    def begin(self):
        with self(bind=self.writer) as session, session.begin():
            yield session


_MIGRATION_LOCK = 7_202_612  # the PostgreSQL advisory lock key of migrations


@contextmanager
def _migration_lock(engine: Engine):
    """Held while migrating: a PostgreSQL advisory lock, or a lock file beside a SQLite file.
    Without it two services starting on a fresh database both create its tables."""
    if engine.dialect.name == "postgresql":
        with engine.connect() as connection:
            connection.execute(text("SELECT pg_advisory_lock(:key)"), {"key": _MIGRATION_LOCK})
            try:
                yield
            finally:
                connection.execute(
                    text("SELECT pg_advisory_unlock(:key)"), {"key": _MIGRATION_LOCK}
                )
        return
    path = engine.url.database
    if engine.dialect.name != "sqlite" or not path or path == ":memory:":
        yield
        return
    import fcntl

    with open(f"{path}.migrate-lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def migrate(url: str, *, shipped_champions: bool = True) -> None:
    """Bring the database at ``url`` to the newest schema (Alembic ``upgrade head``).

    A database created here starts with the shipped champions (:mod:`mentalsim.factory.shipped`)
    unless ``shipped_champions`` is false (an experiment that must start from no model).
    """
    from alembic import command
    from alembic.config import Config
    from alembic.runtime.migration import MigrationContext

    engine = make_engine(url)
    try:
        with _migration_lock(engine):  # services that start together migrate one at a time
            with engine.connect() as connection:
                new = MigrationContext.configure(connection).get_current_revision() is None
            config = Config()
            config.set_main_option("script_location", str(Path(__file__).parent / "migrations"))
            config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
            command.upgrade(config, "head")
        if new and shipped_champions:
            from mentalsim.factory import shipped

            try:
                with make_sessions(engine).begin() as session:
                    shipped.install(session)
            except IntegrityError:
                pass  # another process created the database and installed them meanwhile
    finally:
        engine.dispose()
