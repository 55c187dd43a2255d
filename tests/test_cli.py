"""The ``mentalsim`` command as a user runs it, in a process of its own."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import mentalsim

pytestmark = pytest.mark.integration  # the CLI in a process

ROOT = Path(__file__).resolve().parents[1]


def test_version_prints_the_version_of_pyproject_and_exits_0():
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    run = subprocess.run(
        [sys.executable, "-m", "mentalsim.app.cli.main", "--version"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout == f"mentalsim {version}\n"
    assert mentalsim.__version__ == version
