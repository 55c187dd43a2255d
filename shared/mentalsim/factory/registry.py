"""The model registry: the stored models of every object set and their lifecycle (Section 5).

Each trained model is a row of ``models`` (:class:`mentalsim.factory.storage.Model`); at most
one per object set is the **champion**, what every service predicts with
(:func:`current_champion`; :class:`RegistryChampions` for the services, which reload a champion
as soon as it changes). The trainer's gate (Algorithm 4 line 8,
:func:`mentalsim.factory.training.retrain`) stores new models here as champion or rejected;
by hand, :func:`rollback` makes an earlier version the champion again and pins it until
:func:`unpin`. Every status change is logged in ``model_events`` (:func:`record_event`), and
:func:`list_models` gives the registry with that history. A status flip is one transaction:
readers always find exactly one champion.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable
from typing import Any

from sqlalchemy import Engine, bindparam, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from mentalsim.errors import ConflictError, MentalsimError, NotFoundError, UnavailableError
from mentalsim.factory.storage import Model, ModelEvent, ModelStatus
from mentalsim.ranking import PairwiseRanker
from mentalsim.scene import object_set_key


class ModelError(MentalsimError):
    """A model cannot be fitted (too few training scenes), or a version does not exist or
    cannot take the requested status."""


class UnknownModelError(ModelError, NotFoundError):
    """No model has the requested version (the services: 404)."""


class AlreadyChampionError(ModelError, ConflictError):
    """The model to promote is the champion already (the services: 409)."""


class NotPinnedError(ModelError, ConflictError):
    """The model to unpin is not pinned (the services: 409)."""


def champion_row(session: Session, object_set: str | Iterable[str], *, lock: bool = False):
    """The champion's row of an object set (a key or a list of type names), or None;
    ``lock``: ``SELECT ... FOR UPDATE``, for a transaction that replaces it."""
    key = object_set if isinstance(object_set, str) else object_set_key(object_set)
    query = select(Model).where(Model.object_set == key, Model.status == ModelStatus.CHAMPION)
    if lock:
        query = query.with_for_update()
    return session.scalars(query.order_by(Model.version.desc())).first()


_CHAMPION_VERSION = select(Model.version).where(
    Model.object_set == bindparam("object_set"), Model.status == ModelStatus.CHAMPION
)
_MODEL = select(Model.model).where(Model.version == bindparam("version"))
log = logging.getLogger("mentalsim.registry")


class RegistryChampions:
    """The champions of the registry on ``engine``, as :func:`mentalsim.sequencing.decide` asks
    for them (object set key -> ``(version, model)`` or None), reloaded as soon as one changes.

    Each call looks up the champion's version of its object set (one indexed query, through a
    plain connection: an ORM session cost 0.7 ms a request); only when the version changed is
    the model JSON read and loaded again (about 0.3 s for a shipped one), so no service needs a
    restart after a promotion. While the database does not answer, the champion loaded last is
    served; an object set never loaded raises :class:`UnavailableError` (``mode=auto`` then
    plans instead). Thread-safe.
    """

    def __init__(self, engine: Engine):
        self.engine = engine
        self._models: dict[str, tuple[int, PairwiseRanker]] = {}
        self._lock = threading.Lock()

    def __call__(self, object_set: str) -> tuple[int, PairwiseRanker] | None:
        try:
            return self._lookup(object_set)
        except SQLAlchemyError as error:
            cached = self._models.get(object_set)
            serving = "serving the champion loaded last" if cached else "no model to serve"
            log.warning("model registry unavailable (%s): %s", type(error).__name__, serving)
            if cached is None:
                raise UnavailableError("the model registry is unavailable") from None
            return cached

    def _lookup(self, object_set: str) -> tuple[int, PairwiseRanker] | None:
        with self.engine.connect() as connection:
            version = connection.scalar(_CHAMPION_VERSION, {"object_set": object_set})
            if version is None:
                return None
            cached = self._models.get(object_set)
            if cached is not None and cached[0] == version:
                return cached
            data = connection.scalar(_MODEL, {"version": version})
        loaded = (version, PairwiseRanker.from_dict(data))
        with self._lock:
            self._models[object_set] = loaded
        return loaded


def current_champion(session: Session, object_set: str | Iterable[str]) -> PairwiseRanker | None:
    """The champion of an object set (a key or a list of type names), loaded; None if the
    object set has no model yet. What every service uses to predict."""
    row = champion_row(session, object_set)
    return None if row is None else PairwiseRanker.from_dict(row.model)


def record_event(session: Session, row: Model, actor: str, reason: str | None = None) -> None:
    """Log ``row``'s status as it is now (the registry's history, ``model_events``)."""
    reason = row.reason if reason is None else reason
    session.add(ModelEvent(version=row.version, status=row.status, reason=reason, actor=actor))


def rollback(session: Session, version: int, *, actor: str = "cli") -> Model:
    """Make model ``version`` the champion of its object set again and **pin** it: the gate
    stores later models as rejected until :func:`unpin`. The current champion is retired.
    Both changes are logged. Call inside one transaction (``sessions.begin()``): the flip is
    atomic."""
    row = session.get(Model, version, with_for_update=True)
    if row is None:
        raise UnknownModelError(f"no model version {version} (see mentalsim model list)")
    if row.status == ModelStatus.CHAMPION:  # e.g. the second of two requests for one promotion
        raise AlreadyChampionError(f"model v{version} is already the champion of {row.object_set}")
    current = champion_row(session, row.object_set, lock=True)
    if current is not None:
        current.status, current.reason = ModelStatus.RETIRED, f"rolled back to v{version}"
        current.pinned = False
        session.flush()  # retired before the other is champion: one champion per object set
        record_event(session, current, actor)
    previous = "" if current is None else f" from v{current.version}"
    row.reason = f"rolled back{previous} ({row.status} before), pinned"
    row.status = ModelStatus.CHAMPION
    row.pinned = True
    record_event(session, row, actor)
    return row


def unpin(session: Session, version: int, *, actor: str = "cli") -> Model:
    """Let the gate replace the pinned champion ``version`` again (logged)."""
    row = session.get(Model, version, with_for_update=True)
    if row is None:
        raise UnknownModelError(f"no model version {version} (see mentalsim model list)")
    if not row.pinned:
        raise NotPinnedError(f"model v{version} is not pinned")
    row.pinned = False
    record_event(session, row, actor, reason="unpinned: the gate may replace it again")
    return row


def list_models(session: Session, object_set: str | None = None) -> list[dict[str, Any]]:
    """The registry, newest first, without the model coefficients, each model with its
    ``history`` (its logged status changes, oldest first) and whether it is ``pinned``."""
    query = select(Model).order_by(Model.version.desc())
    if object_set:
        query = query.where(Model.object_set == object_set)
    models = list(session.scalars(query))
    history: dict[int, list[dict[str, str]]] = {}
    events = select(ModelEvent).where(ModelEvent.version.in_([m.version for m in models]))
    for event in session.scalars(events.order_by(ModelEvent.id)):
        history.setdefault(event.version, []).append({
            "status": event.status, "reason": event.reason, "actor": event.actor,
            "at": event.at.isoformat(timespec="seconds"),
        })  # fmt: skip
    return [
        {
            "version": m.version,
            "object_set": m.object_set,
            "campaign_id": m.campaign_id,
            "status": m.status,
            "reason": m.reason,
            "parent_version": m.parent_version,
            "training_scenes": m.training_scenes,
            "metrics": m.metrics,
            "pinned": m.pinned,
            "created_at": m.created_at.isoformat(timespec="seconds"),
            "history": history.get(m.version, []),
        }
        for m in models
    ]
