"""``python -m mentalsim_dashboard``: serve the dashboard with uvicorn (``mentalsim dashboard``)."""

from __future__ import annotations

import sys

import uvicorn

from mentalsim.errors import MentalsimError
from mentalsim.factory.settings import load_settings


def main() -> None:
    try:
        settings = load_settings()
    except MentalsimError as error:  # a malformed variable: one line, not a traceback
        print(f"mentalsim dashboard: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    uvicorn.run(
        "mentalsim_dashboard.main:create_app",
        factory=True,
        host=settings.dashboard_host,  # only this machine unless set
        port=settings.dashboard_port,
        log_level="info",
    )


if __name__ == "__main__":
    main()
