"""``python -m mentalsim_dashboard``: serve the dashboard with uvicorn (``mentalsim dashboard``)."""

from __future__ import annotations

import os

import uvicorn


def main() -> None:
    host = os.environ.get("MENTALSIM_DASHBOARD_HOST", "127.0.0.1")  # only this machine unless set
    port = int(os.environ.get("MENTALSIM_DASHBOARD_PORT", "8001"))
    uvicorn.run(
        "mentalsim_dashboard.main:create_app",
        factory=True,
        host=host,
        port=port,
        log_level="info",
    )


if __name__ == "__main__":
    main()
