"""The API key of the routes that change state: from ``MENTALSIM_API_KEY``, or generated on first
start into ``$MENTALSIM_VAR/api-key`` (mode 0600) and printed once."""

from __future__ import annotations

import hmac
import os
import secrets
import sys
from pathlib import Path

KEY_FILE = "api-key"


def load_or_create_key(var_dir: Path) -> str:
    key = os.environ.get("MENTALSIM_API_KEY")
    if key:
        return key
    path = var_dir / KEY_FILE
    if path.exists():
        return path.read_text().strip()
    var_dir.mkdir(parents=True, exist_ok=True)
    key = secrets.token_urlsafe(32)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "w") as handle:
        handle.write(key + "\n")
    print(f"mentalsim api: generated API key {key} (stored in {path})", file=sys.stderr)
    return key


def key_matches(given: str | None, key: str) -> bool:
    """Constant-time comparison, so the key cannot be guessed byte by byte from timings."""
    return given is not None and hmac.compare_digest(given.encode(), key.encode())
