"""Errors a user can cause. Each message names the problem and the field or file involved.

The CLI prints any of them as one line. A service answers by the error's role
(:mod:`mentalsim.app.http`): :class:`NotFoundError` 404, :class:`ConflictError` 409,
:class:`BusyError` 429, :class:`UnavailableError` 503, any other 422 (invalid input).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


class MentalsimError(Exception):
    """Base class: the CLI prints these as one line, the services as a 4xx."""


class SceneError(MentalsimError, ValueError):
    """A scene, object or scenario description is invalid."""


class RankingInputError(MentalsimError, ValueError):
    """Features or rankings given to a label ranker are invalid."""


class CalibrationError(MentalsimError, ValueError):
    """A visibility calibration cannot be made, or a calibration file is invalid."""


class FeatureError(MentalsimError, ValueError):
    """An unknown scene feature encoding, or feature names of no encoding."""


class ConflictError(MentalsimError):
    """The request conflicts with what is stored, e.g. a name taken (the services: 409)."""


class UnavailableError(MentalsimError):
    """A service this needs (the database, the model registry) does not answer now; retrying
    later may succeed (the services: 503 with ``Retry-After``)."""


class StoppedError(MentalsimError):
    """The caller stopped the work before its answer (a server's client disconnected)."""


class NotFoundError(MentalsimError):
    """What the request names does not exist: a campaign, a scene of one, a model version
    (the services: 404)."""


class BusyError(MentalsimError):
    """As much of this work runs as the machine allows; retrying after ``retry_after`` seconds
    may succeed (the services: 429 with ``Retry-After``)."""

    def __init__(self, message: str, retry_after: int):
        super().__init__(message)
        self.retry_after = retry_after


def read_json(path: str | Path, what: str, error: type[MentalsimError] = MentalsimError) -> Any:
    """The JSON value in ``path``, a ``what`` file (e.g. ``"scene"``); ``error`` says that it is
    missing, unreadable or not JSON, naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as problem:
        raise error(f"{what} file {str(path)!r} not found") from problem
    except (OSError, UnicodeDecodeError) as problem:
        raise error(f"cannot read {what} file {str(path)!r}: {problem}") from problem
    try:
        return json.loads(text)
    except json.JSONDecodeError as problem:
        raise error(f"{what} file {str(path)!r} is not valid JSON: {problem}") from problem
