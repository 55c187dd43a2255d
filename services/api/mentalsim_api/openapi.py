"""What the OpenAPI document says beyond the routes' types (issue 16): the errors each route
can answer, with the one body every exception handler of ``main.py`` gives (:class:`Message`),
and the README's example scenes (``examples/*.json``) for Swagger's "Try it out"."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mentalsim_api.schemas import Message

#: What each error status means wherever it applies; a route adds what is its own.
ERRORS = {
    400: "malformed JSON body",
    401: "missing or wrong X-API-Key: this route changes state",
    404: "not found",
    409: "a conflict with the stored data",
    413: "request body larger than 256 KiB",
    422: "invalid request: the detail names the field that is wrong",
    429: "planning is at its limit (MENTALSIM_API_MAX_PLANS): retry after Retry-After "
    "seconds, or use mode=model",
    503: "the database is unavailable (down, locked or busy): retry after Retry-After seconds",
}


def errors(*statuses: int, own: dict[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """The ``responses`` of a route that can answer ``statuses`` (described in general) and
    ``own`` (status -> what it means for this route), each with a :class:`Message` body."""
    own = own or {}
    return {
        status: {"model": Message, "description": own.get(status, ERRORS[status])}
        for status in sorted({*statuses, *own})
    }


def scene_errors(parameter: str, invalid: str) -> dict[int | str, dict[str, Any]]:
    """The ``responses`` of a route that plans a posted scene, with ``parameter=model`` asking
    for its object set's champion; ``invalid``: what its 422 means."""
    return errors(400, 413, 429, own={
        404: f"{parameter}=model and no model for the object set",
        422: invalid,
        503: f"{parameter}=model while the model registry is unavailable",
    })  # fmt: skip


def _examples_dir() -> Path | None:
    """``examples/`` of the checkout this package runs from, else of the working directory
    (the image's ``/app``); ``None`` where there is none (the document then has no examples)."""
    for candidate in (Path(__file__).resolve().parents[3] / "examples", Path("examples")):
        if candidate.is_dir():
            return candidate
    return None


def scene_examples() -> dict[str, dict[str, Any]]:
    """The example scenes as OpenAPI examples, by file name: ``{"logistics_scene": {"summary":
    ..., "value": scene}}``."""
    directory = _examples_dir()
    if directory is None:
        return {}
    return {
        path.stem: {"summary": f"examples/{path.name}", "value": json.loads(path.read_text())}
        for path in sorted(directory.glob("*.json"))
    }
