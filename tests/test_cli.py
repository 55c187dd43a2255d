"""The ``mentalsim`` command as a user runs it, in a process of its own."""

from __future__ import annotations

import os
import re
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


def test_the_help_of_the_campaign_options_states_the_campaign_specs_defaults():
    """The options take the spec's defaults (left out, they are not passed): the help says so."""
    from mentalsim.factory.jobs import CampaignSpec

    fields = CampaignSpec.__pydantic_fields__
    for command in (["enqueue"], ["campaign", "create"]):
        run = subprocess.run(
            [sys.executable, "-m", "mentalsim.app.cli.main", *command, "--help"],
            capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"},
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        for field in ("variants", "repetitions", "seed", "noise"):
            default = re.escape(f"({fields[field].default:g})")
            assert re.search(rf"--{field} [A-Z]+\s+[^\n]*{default}\n", run.stdout), field
