"""Injected dependencies as ``Annotated`` aliases (as in the API's ``deps.py``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session, sessionmaker

from mentalsim.settings import Settings


@dataclass
class State:
    settings: Settings
    sessions: sessionmaker
    refresh: float  # seconds between the page's polls of the live panels


def _state(request: Request) -> State:
    return request.app.state.mentalsim


def _session(state: Annotated[State, Depends(_state)]):
    with state.sessions() as session:
        yield session


StateDep = Annotated[State, Depends(_state)]
SessionDep = Annotated[Session, Depends(_session)]
