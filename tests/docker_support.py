"""The real Docker engine for the image and Compose tests: its client, or a skip (issue 15).

Without an engine the tests skip, except on CI (``CI=true``) with ``docker`` on PATH, where
they fail. The image is built once per test session by scripts/docker-build (conftest.py).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMAGE = "mentalsim:test"
BUILD_TIMEOUT = 1800  # cold: base ~3 min, wheelhouse ~0.5 min, image ~2.5 min on 2 cores


def _on_ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


def docker_client() -> str:
    """The docker client, once its engine answers; else a skip, or on CI a failure."""
    docker = shutil.which("docker")
    if docker:
        info = subprocess.run([docker, "info"], capture_output=True, text=True, timeout=60)
        if info.returncode == 0:
            return docker
        reason = f"no Docker engine answers `docker info`: {info.stderr.strip()[-300:]}"
    else:
        reason = "docker is not on PATH"
    if docker and _on_ci():
        pytest.fail(f"CI=true and docker is on PATH, but {reason}")
    pytest.skip(reason)


def compose_command() -> list[str]:
    """Compose v2 (``docker compose``) where it is installed, else docker-compose 1.x; a skip
    without either, or on CI a failure."""
    docker = docker_client()
    if subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    if legacy := shutil.which("docker-compose"):
        return [legacy]
    reason = "neither `docker compose` nor `docker-compose` is installed"
    if _on_ci():
        pytest.fail(f"CI=true and docker is on PATH, but {reason}")
    pytest.skip(reason)


def build_image(log: Path) -> tuple[str, str]:
    """(docker client, tag) of the image built by scripts/docker-build as :data:`IMAGE`."""
    docker = docker_client()
    with log.open("w") as out:
        build = subprocess.run(
            [str(ROOT / "scripts" / "docker-build")],
            env={**os.environ, "IMAGE": IMAGE},
            stdout=out,
            stderr=subprocess.STDOUT,
            timeout=BUILD_TIMEOUT,
        )
    assert build.returncode == 0, f"scripts/docker-build failed:\n{log.read_text()[-4000:]}"
    return docker, IMAGE
