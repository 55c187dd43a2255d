"""``python -m mentalsim_api``: serve the API with uvicorn (``mentalsim api`` runs this)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import uvicorn

from mentalsim.errors import MentalsimError
from mentalsim.factory.settings import load_settings
from mentalsim_api.security import load_or_create_key

#: seconds a SIGTERM leaves requests in progress before it stops them (and their planning)
SHUTDOWN_GRACE = 5


def prepare_multiprocess(var_dir: Path) -> Path:
    """Point ``PROMETHEUS_MULTIPROC_DIR`` at an empty directory before prometheus_client is
    imported here or in a worker (``$MENTALSIM_VAR/metrics``, emptied: counters start at 0
    with the server), unless it is set (``mentalsim_api.metrics``)."""
    if configured := os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        return Path(configured)
    directory = var_dir / "metrics"
    shutil.rmtree(directory, ignore_errors=True)
    directory.mkdir(parents=True)
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(directory)
    return directory


def main() -> None:
    settings = load_settings()
    try:  # before any worker starts: a bad key is one line, and every worker reads one file
        load_or_create_key(settings)
    except MentalsimError as error:
        print(f"mentalsim api: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    prepare_multiprocess(settings.var_dir)  # /metrics adds up every worker's counters
    uvicorn.run(
        "mentalsim_api.main:create_app",
        factory=True,
        host=settings.api_host,
        port=settings.api_port,
        workers=settings.api_workers,
        log_level="info",
        timeout_graceful_shutdown=SHUTDOWN_GRACE,
    )


if __name__ == "__main__":
    main()
