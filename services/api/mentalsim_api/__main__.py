"""``python -m mentalsim_api``: serve the API with uvicorn (``mentalsim api`` runs this)."""

from __future__ import annotations

import os

import uvicorn


def main() -> None:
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
