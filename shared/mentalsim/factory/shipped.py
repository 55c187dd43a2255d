"""Shipped champions: learned strategies trained at full size, that a new registry starts with.

The learned strategy is what the system exists for (Section 4): a fresh install should answer
``POST /v1/sequence`` with a good learned order before it has run any campaign of its own.
``data/champions/`` holds one RPC model file per object set of the built-in scenarios
(``<object set key>.json``, :meth:`mentalsim.ranking.PairwiseRanker.load`) and ``index.json``
with what each was trained on and how (the command that re-derives it without planning again).

:func:`install` puts them into a registry as the champions of object sets that have no model
yet; :func:`mentalsim.factory.storage.migrate` does so when it creates a database. A campaign's
model then replaces a shipped champion only through the gate (Algorithm 4), on the campaign's own
test scenes, like any other champion.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from mentalsim.errors import MentalsimError, read_json

DIRECTORY = Path(__file__).parents[1] / "data" / "champions"  # mentalsim/data
INDEX = "index.json"


def entries(directory: Path = DIRECTORY) -> list[dict[str, Any]]:
    """The shipped champions of ``directory``'s index (none if it has no index)."""
    path = directory / INDEX
    if not path.exists():
        return []
    index = read_json(path, "shipped-champion index")
    try:
        return [dict(entry) for entry in index["champions"]]
    except (ValueError, KeyError, TypeError) as error:
        raise MentalsimError(f"{path}: not a shipped-champion index ({error})") from None


def ship(
    model_path: Path, object_set: str, entry: dict[str, Any], directory: Path = DIRECTORY
) -> Path:
    """Ship the model file ``model_path`` as the champion of ``object_set`` (its registry key):
    copy it to ``directory/<key>.json`` and record ``entry`` (``training_scenes``,
    ``trained_on``, ``command``, ``metrics``) in the index, replacing that object set's entry."""
    from mentalsim.ranking import PairwiseRanker

    PairwiseRanker.load(model_path)  # only a model that loads is shipped
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / f"{object_set}.json"
    if Path(model_path).resolve() != target.resolve():
        target.write_text(Path(model_path).read_text())
    kept = [e for e in entries(directory) if e["object_set"] != object_set]
    record = {"object_set": object_set, "file": target.name, **entry}
    champions = sorted([*kept, record], key=lambda e: e["object_set"])
    (directory / INDEX).write_text(json.dumps({"champions": champions}, indent=2) + "\n")
    return target


def install(session: Session, directory: Path = DIRECTORY) -> list[int]:
    """Make each shipped champion the champion of its object set, where the registry has no
    model of that object set yet; returns the new versions. Call inside a transaction."""
    from mentalsim.factory.registry import record_event
    from mentalsim.factory.storage import Model, ModelStatus
    from mentalsim.ranking import PairwiseRanker

    versions = []
    for entry in entries(directory):
        key = entry["object_set"]
        if session.scalar(select(Model.version).where(Model.object_set == key).limit(1)):
            continue
        model = PairwiseRanker.load(directory / entry["file"])  # checks the file before it serves
        row = Model(
            object_set=key,
            campaign_id=None,
            status=ModelStatus.CHAMPION,
            reason=f"shipped champion: {entry['trained_on']}",
            parent_version=None,
            training_scenes=int(entry["training_scenes"]),
            metrics={"shipped": True, **entry.get("metrics", {})},
            model=model.to_dict(),
        )
        session.add(row)
        session.flush()
        record_event(session, row, "shipped")
        versions.append(row.version)
    return versions
