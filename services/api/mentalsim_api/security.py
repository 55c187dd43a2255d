"""The API key of the routes that change state: from ``MENTALSIM_API_KEY``, or generated on first
start into ``$MENTALSIM_VAR/api-key`` (mode 0600), never printed; with
``MENTALSIM_API_KEY_REQUIRED=1`` never generated (issue 15). A key shorter than
:data:`MIN_KEY_LENGTH` characters refuses to start, so an empty or truncated key file can
never let an empty ``X-API-Key`` header in."""

from __future__ import annotations

import hmac
import os
import secrets
import sys
from pathlib import Path

from mentalsim.errors import MentalsimError
from mentalsim.factory.settings import Settings, missing_api_key

KEY_FILE = "api-key"
MIN_KEY_LENGTH = 16


class ApiKeyError(MentalsimError):
    """The configured API key is unusable."""


def load_or_create_key(settings: Settings) -> str:
    """The key: the environment's, the key file's, or a new one written to the key file.

    Raises
    ------
    ApiKeyError
        Naming the variable or file whose key is shorter than :data:`MIN_KEY_LENGTH`, or
        the key is required and not set.
    """
    if problem := missing_api_key(settings):
        raise ApiKeyError(problem)
    if settings.api_key:
        return _usable(settings.api_key, "MENTALSIM_API_KEY")
    path = settings.var_dir / KEY_FILE
    if not path.exists():
        _create(path)
    return _usable(path.read_text().strip(), str(path))


def _create(path: Path) -> None:
    """Write a new key atomically: a complete temporary file linked into place, so a reader
    never sees a partial key and of two starting processes the first one's key wins."""
    path.parent.mkdir(parents=True, exist_ok=True)
    key = secrets.token_urlsafe(32)
    scratch = path.with_name(f".{path.name}.{os.getpid()}")
    descriptor = os.open(scratch, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as handle:
        handle.write(key + "\n")
    try:
        os.link(scratch, path)
    except FileExistsError:
        return  # another process created it meanwhile: that one is the key
    finally:
        scratch.unlink()
    print(f"mentalsim api: generated an API key, stored in {path} (mode 0600)", file=sys.stderr)


def _usable(key: str, source: str) -> str:
    if len(key) < MIN_KEY_LENGTH:
        raise ApiKeyError(
            f"{source}: the API key has {len(key)} characters, at least {MIN_KEY_LENGTH} are "
            "needed; set MENTALSIM_API_KEY to a longer one, or delete the key file so that a "
            "new key is generated"
        )
    return key


def key_matches(given: str | None, key: str) -> bool:
    """Constant-time comparison, so the key cannot be guessed byte by byte from timings; an
    empty header is no key."""
    return bool(given) and hmac.compare_digest(given.encode(), key.encode())
