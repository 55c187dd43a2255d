"""scripts/bootstrap in a repository of its own: a .venv that is missing, broken, of another
Python or half made is (re-)created; a Python that is not 3.11, or one that cannot make a
virtual environment, is refused in one line that says what to do.

The repository is a package of no code and no dependencies, built by an in-tree backend, and
pip looks at no index: an install takes seconds and needs no network.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration  # starts bash, Python and pip

ROOT = Path(__file__).resolve().parents[1]

BACKEND = '''\
"""A PEP 517/660 backend whose wheel holds metadata only."""
import base64, hashlib, zipfile

DIST = "fake-0.dist-info"
FILES = {
    f"{DIST}/METADATA": "Metadata-Version: 2.1\\nName: fake\\nVersion: 0\\nProvides-Extra: test\\n",
    f"{DIST}/WHEEL": "Wheel-Version: 1.0\\nRoot-Is-Purelib: true\\nTag: py3-none-any\\n",
}


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    name = "fake-0-py3-none-any.whl"
    records = []
    with zipfile.ZipFile(f"{wheel_directory}/{name}", "w") as wheel:
        for path, text in FILES.items():
            data = text.encode()
            digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=")
            records.append(f"{path},sha256={digest.decode()},{len(data)}")
            wheel.writestr(path, data)
        wheel.writestr(f"{DIST}/RECORD", "\\n".join([*records, f"{DIST}/RECORD,,", ""]))
    return name


build_editable = build_wheel
'''

PYPROJECT = """\
[build-system]
requires = []
build-backend = "fake_backend"
backend-path = ["."]
"""


@pytest.fixture
def repo(tmp_path):
    """A repository root with scripts/bootstrap, a trivial package and empty constraints."""
    (tmp_path / "scripts").mkdir()
    shutil.copy2(ROOT / "scripts" / "bootstrap", tmp_path / "scripts" / "bootstrap")
    (tmp_path / "pyproject.toml").write_text(PYPROJECT)
    (tmp_path / "fake_backend.py").write_text(BACKEND)
    (tmp_path / "constraints.txt").write_text("")
    return tmp_path


def _bootstrap(repo: Path, python: str | Path = sys.executable) -> subprocess.CompletedProcess:
    """Source scripts/bootstrap as scripts/run does, then print the python on PATH."""
    env = {**os.environ, "PYTHON": str(python), "PIP_NO_INDEX": "1"}
    env.pop("VIRTUAL_ENV", None)
    script = 'source "$0"; echo "python on PATH: $(command -v python)"'
    return subprocess.run(
        ["bash", "-c", script, str(repo / "scripts" / "bootstrap")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _fake_python(path: Path, body: str) -> Path:
    """An executable shell script standing in for a Python."""
    path.write_text(f"#!/bin/sh\n{body}\n")
    path.chmod(0o755)
    return path


def _break_by_a_binary_file(venv: Path) -> None:
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_bytes(b"\x7fELF\x00not a program")
    (venv / "bin" / "python").chmod(0o755)


def _break_by_another_python(venv: Path) -> None:
    (venv / "bin").mkdir(parents=True)
    _fake_python(venv / "bin" / "python", "echo 3.12")


def _break_by_a_venv_without_pip(venv: Path) -> None:
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)


@pytest.mark.parametrize(
    ("make", "says"),
    [
        (None, "mentalsim: creating"),
        (_break_by_a_binary_file, "re-creating .*: its bin/python does not run"),
        (_break_by_another_python, "re-creating .*: its Python is 3.12, not 3.11"),
        (_break_by_a_venv_without_pip, r"re-creating .*: it has no pip \(half made\)"),
    ],
    ids=["missing", "broken-python", "python-3.12", "no-pip"],
)
def test_a_missing_or_broken_venv_is_created_again_and_installed_into(repo, make, says):
    venv = repo / ".venv"
    if make is not None:
        make(venv)

    run = _bootstrap(repo)

    assert run.returncode == 0, run.stderr
    first_line = run.stderr.splitlines()[0]
    assert re.search(says, first_line), run.stderr
    version = subprocess.run(
        [venv / "bin" / "python", "-c", "import sys; print(sys.version_info[:2])"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert version.stdout.strip() == "(3, 11)"
    assert list((venv / "lib").glob("python3.11/site-packages/fake-0.dist-info"))
    assert (venv / ".mentalsim-installed").is_file()
    assert f"python on PATH: {venv}/bin/python" in run.stdout

    again = _bootstrap(repo)  # a sound, installed .venv is left as it is
    assert again.returncode == 0
    assert again.stderr == ""


def test_a_python_that_is_not_3_11_is_refused_in_one_line_naming_the_fix(repo, tmp_path):
    python = _fake_python(tmp_path / "python3.12", "echo 3.12")

    run = _bootstrap(repo, python)

    assert run.returncode == 1
    assert "python on PATH" not in run.stdout  # the sourcing script stopped too
    [line] = run.stderr.splitlines()
    assert f"{python} is Python 3.12" in line
    assert "install Python 3.11" in line
    assert "PYTHON=/path/to/python3.11" in line
    assert not (repo / ".venv").exists()


def test_a_broken_venv_is_kept_when_no_python_3_11_could_replace_it(repo, tmp_path):
    _break_by_another_python(repo / ".venv")
    python = _fake_python(tmp_path / "python", "exit 127")

    run = _bootstrap(repo, python)

    assert run.returncode == 1
    assert f"{python} is not a Python that runs" in run.stderr
    assert (repo / ".venv" / "bin" / "python").read_text() == "#!/bin/sh\necho 3.12\n"


def test_a_python_without_venv_support_is_told_to_install_python3_11_venv_and_leaves_no_venv(
    repo, tmp_path
):
    # What Debian's python3.11 does without the python3.11-venv package: it makes the
    # directory and its python, then fails on ensurepip.
    python = _fake_python(
        tmp_path / "python3.11",
        'if [ "$1" = -m ] && [ "$2" = venv ]; then\n'
        '  mkdir -p "$3/bin" && ln -s /usr/bin/true "$3/bin/python"\n'
        '  echo "The virtual environment was not created successfully because ensurepip is'
        ' not available."\n'
        "  echo 'On Debian/Ubuntu systems, you need to install the python3-venv package'\n"
        "  echo '    apt install python3.11-venv'\n"
        "  exit 1\n"
        "fi\n"
        "echo 3.11",
    )

    run = _bootstrap(repo, python)

    assert run.returncode == 1
    assert run.stderr.splitlines()[0].startswith("mentalsim: creating")
    [line] = run.stderr.splitlines()[1:]
    assert "install the python3.11-venv package (apt install python3.11-venv)" in line
    assert not (repo / ".venv").exists()
