"""The Docker image, built the way a newcomer builds it (scripts/docker-build), on a real engine.

The machine has no container registry: the base comes from debootstrap
(scripts/docker-base), the Python dependencies from a wheelhouse made on the host
(scripts/wheelhouse), and the build runs with no network. Both are reused when present, so
only the first run on a machine pays for them (docs/benchmarks.md#docker-image-issue-15). Every
container runs with ``--network none``. The image is conftest.py's ``image`` fixture, built
once per session (docker_support.py): without an engine the tests skip, except on CI
(``CI=true``) with ``docker`` on PATH, where they fail.
"""

from __future__ import annotations

import subprocess

import pytest

# serial: with the compose stack: one image build per session
pytestmark = [pytest.mark.compose, pytest.mark.serial]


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
        "from mentalsim.factory.settings import load_settings\n"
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
    assert cache == "/home/mentalsim/cache/visibility"  # the compose file's cache volume
