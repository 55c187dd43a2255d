"""The Docker image, built the way a newcomer builds it (scripts/docker-build), on a real engine.

The machine has no container registry: the base comes from debootstrap
(scripts/docker-base), the Python dependencies from a wheelhouse made on the host
(scripts/wheelhouse), and the build runs with no network. Both are reused when present, so
only the first run on a machine pays for them (docs/benchmarks.md#docker-image). Every
container runs with ``--network none``. Without an engine the tests skip, except on CI
(``CI=true``) with ``docker`` on PATH, where they fail.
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


def _docker() -> str:
    """The docker client, once its engine answers; else a skip, or on CI a failure."""
    docker = shutil.which("docker")
    if docker:
        info = subprocess.run([docker, "info"], capture_output=True, text=True, timeout=60)
        if info.returncode == 0:
            return docker
        reason = f"no Docker engine answers `docker info`: {info.stderr.strip()[-300:]}"
    else:
        reason = "docker is not on PATH"
    if docker and os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true and docker is on PATH, but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    """The image built by scripts/docker-build, tagged mentalsim:test (untagged afterwards)."""
    docker = _docker()
    log = tmp_path_factory.mktemp("docker") / "build.log"
    with log.open("w") as out:
        build = subprocess.run(
            [str(ROOT / "scripts" / "docker-build")],
            env={**os.environ, "IMAGE": IMAGE},
            stdout=out,
            stderr=subprocess.STDOUT,
            timeout=BUILD_TIMEOUT,
        )
    text = log.read_text()
    assert build.returncode == 0, f"scripts/docker-build failed:\n{text[-4000:]}"
    yield docker, IMAGE
    # keep the layers: they are the next build's cache
    subprocess.run([docker, "image", "rm", "--no-prune", IMAGE], capture_output=True)


def _run(image, *command: str, timeout: float = 120) -> subprocess.CompletedProcess:
    docker, tag = image
    return subprocess.run(
        [docker, "run", "--rm", "--network", "none", tag, *command],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_image_answers_help_by_default(image):
    result = _run(image)  # the image's CMD: mentalsim --help
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: mentalsim")
    assert "plan" in result.stdout


def test_image_plans_a_scene_without_network(image):
    """pybullet simulates the shipped example inside the container, with no network."""
    result = _run(
        image, "mentalsim", "plan", "examples/logistics_scene.json", "--nominal", "--processes", "1"
    )
    assert result.returncode == 0, result.stderr
    # the noiseless optimum of the example, as on the host
    assert "nominal plan: box_top -> box_bottom -> bottle -> barrel  cost 3.000" in result.stdout


def test_image_runs_as_mentalsim_with_writable_var_and_cache(image):
    """Not root, and the runtime data and the calibration cache (R10) go where it may write."""
    probe = (
        "import getpass, os\n"
        "from mentalsim.settings import load_settings\n"
        "from mentalsim.visibility import default_cache_dir\n"
        "cache = default_cache_dir()\n"
        "cache.mkdir(parents=True, exist_ok=True)\n"
        "(cache / 'probe.json').write_text('{}')\n"
        "print(os.getuid(), getpass.getuser(), load_settings().var_dir, cache)\n"
    )
    result = _run(image, "python", "-c", probe)
    assert result.returncode == 0, result.stderr
    uid, user, var_dir, cache = result.stdout.split()
    assert int(uid) != 0
    assert user == "mentalsim"
    assert var_dir == "/home/mentalsim/var"
    assert cache == "/home/mentalsim/var/visibility"
