"""The champion models the API serves, reloaded as soon as the trainer promotes a new one.

Each request looks up the champion's version of its object set (one indexed query, through a
plain connection: an ORM session cost 0.7 ms a request); only when the version changed is the
model JSON read and loaded again. No restart is needed. While the
database does not answer, the champion loaded last is served; an object set never loaded
raises :class:`mentalsim.errors.UnavailableError`, so ``mode=auto`` plans instead.
"""

from __future__ import annotations

import logging
import threading

from sqlalchemy import Engine, bindparam, select
from sqlalchemy.exc import SQLAlchemyError

from mentalsim.errors import UnavailableError
from mentalsim.factory.storage import Model, ModelStatus
from mentalsim.ranking import PairwiseRanker

log = logging.getLogger("mentalsim.api")


_VERSION = select(Model.version).where(
    Model.object_set == bindparam("object_set"), Model.status == ModelStatus.CHAMPION
)
_MODEL = select(Model.model).where(Model.version == bindparam("version"))


class Champions:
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
            version = connection.scalar(_VERSION, {"object_set": object_set})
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
