"""``python -m mentalsim_api``: serve the API with uvicorn (``mentalsim api`` runs this)."""

from __future__ import annotations

import os
import sys

import uvicorn

from mentalsim.errors import MentalsimError
from mentalsim.settings import load_settings
from mentalsim_api.security import load_or_create_key


def main() -> None:
    try:  # before any worker starts: a bad key is one line, and every worker reads one file
        load_or_create_key(load_settings().var_dir)
    except MentalsimError as error:
        print(f"mentalsim api: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    host = os.environ.get("MENTALSIM_API_HOST", "127.0.0.1")  # only this machine unless set
    port = int(os.environ.get("MENTALSIM_API_PORT", "8000"))
    uvicorn.run(
        "mentalsim_api.main:create_app",
        factory=True,
        host=host,
        port=port,
        workers=int(os.environ.get("MENTALSIM_API_WORKERS", "1")),
        log_level="info",
    )


if __name__ == "__main__":
    main()
