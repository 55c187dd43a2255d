"""What the ``mentalsim`` commands print: a result as JSON (``--json``) or for a reader."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any


def print_result(result: Any, as_json: bool, show: Callable[[Any], None]) -> int:
    """Print ``result`` as indented JSON, or as ``show`` writes it; the exit status 0."""
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        show(result)
    return 0


def print_figures(report: dict, prefix: str = "") -> None:
    """A benchmark's summary figures one per line, ``group.name: value`` for a nested group
    (e.g. one run or scenario); lists are left out."""
    for key, value in report.items():
        if isinstance(value, dict):
            print_figures(value, f"{prefix}{key}.")
        elif not isinstance(value, list):
            print(f"{prefix}{key}: {value}")
