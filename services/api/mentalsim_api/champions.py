"""The champion models the API serves, reloaded as soon as the trainer promotes a new one.

Each request looks up the champion's version of its object set (one indexed query); only when
the version changed is the model JSON read and loaded again. No restart is needed.
"""

from __future__ import annotations

import threading

from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from mentalsim.ranking import RPCRanker
from mentalsim.storage import Model


class Champions:
    def __init__(self, sessions: sessionmaker):
        self.sessions = sessions
        self._models: dict[str, tuple[int, RPCRanker]] = {}
        self._lock = threading.Lock()

    def __call__(self, object_set: str) -> tuple[int, RPCRanker] | None:
        with self.sessions() as session:
            version = session.scalar(
                select(Model.version).where(
                    Model.object_set == object_set, Model.status == "champion"
                )
            )
            if version is None:
                return None
            cached = self._models.get(object_set)
            if cached is not None and cached[0] == version:
                return cached
            data = session.scalar(select(Model.model).where(Model.version == version))
        loaded = (version, RPCRanker.from_dict(data))
        with self._lock:
            self._models[object_set] = loaded
        return loaded
