"""The repository stands alone: its documentation links resolve inside it, and no file points
into a folder beside the checkout that users do not have. Its functions stay short enough to
read (issue 18)."""

from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
HANDBOOK = "../" + "shared"  # spelled in two parts, so that this file does not contain it

_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"(`+).*?\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_DEFINITION = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?([^\s>]+)>?")
_HEADING = re.compile(r"^#{1,6}\s+(.*?)(?:\s+#+)?\s*$")
_SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:", re.IGNORECASE)
_DOCS_REFERENCE = re.compile(r"(?<![\w./-])(docs/[\w./-]+\.md)(?:#([\w-]+))?")
#: The longest a function may be: lines from its ``def`` to the end of its body.
MAX_FUNCTION_LINES = 80
#: The directories whose functions are held to it.
SHORT_FUNCTION_DIRECTORIES = ("shared", "services")
#: Generated-style code that is exempt: the database migrations.
LONG_FUNCTION_EXEMPT = ("shared/mentalsim/factory/migrations",)


def _files() -> list[str]:
    """The repository's files: tracked ones and new ones not ignored, as git lists them."""
    try:
        run = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return sorted({f for f in run.stdout.splitlines() if (ROOT / f).is_file()})


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary file."""
    data = path.read_bytes()
    if b"\0" in data:
        return None
    return data.decode("utf-8", errors="replace")


def _prose(text: str):
    """(line number, line) outside fenced code blocks, with code spans removed."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            yield number, _CODE_SPAN.sub("", line)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: link text kept, lower case, punctuation other than hyphens
    and underscores dropped, each space a hyphen."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors of a Markdown file's headings; a repeated heading gets -1, -2, ..."""
    found: set[str] = set()
    seen: dict[str, int] = {}
    fenced = False
    for line in path.read_text().splitlines():
        if _FENCE.match(line):
            fenced = not fenced
        elif not fenced and (match := _HEADING.match(line)):
            base = slug(match[1])
            found.add(f"{base}-{seen[base]}" if base in seen else base)
            seen[base] = seen.get(base, 0) + 1
    return found


def _problem(source: Path, target: str) -> str | None:
    """What is wrong with a relative link from ``source``, or None."""
    name, _, anchor = unquote(target).partition("#")
    path = (source.parent / name).resolve() if name else source
    if not path.is_relative_to(ROOT) or not path.exists():
        return "no such file in the repository"
    if anchor and path.suffix == ".md" and anchor not in anchors(path):
        return f"no heading #{anchor} in {path.relative_to(ROOT)}"
    return None


def _documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_github_slugs_follow_its_rules():
    assert slug("Retrain, evaluate, gate (`mentalsim.factory.training`)") == (
        "retrain-evaluate-gate-mentalsimfactorytraining"
    )
    assert slug("What if: an order, carried out (`POST /v1/simulate`)") == (
        "what-if-an-order-carried-out-post-v1simulate"
    )
    assert slug("Weights (Eq. 3.3)") == "weights-eq-33"
    assert slug("τ_w and [the gate](trainer.md)") == "τ_w-and-the-gate"


def test_every_relative_link_in_the_docs_resolves_inside_the_repository():
    broken = []
    for document in _documents():
        name = document.relative_to(ROOT).as_posix()
        for number, line in _prose(document.read_text()):
            for match in [*_LINK.finditer(line), *_DEFINITION.finditer(line)]:
                target = match[1]
                if _SCHEME.match(target):
                    continue  # http:, https:, mailto:
                if problem := _problem(document, target):
                    broken.append(f"{name}:{number}: ({target}): {problem}")
    assert broken == []


def test_every_docs_reference_in_the_code_names_an_existing_file_and_heading():
    broken = []
    for name in _files():
        if name.endswith(".md") or (text := _text(ROOT / name)) is None:
            continue  # Markdown files' links are the test above's
        for number, line in enumerate(text.splitlines(), 1):
            for match in _DOCS_REFERENCE.finditer(line):
                target = match[1] + (f"#{match[2]}" if match[2] else "")
                if problem := _problem(ROOT / "README.md", target):
                    broken.append(f"{name}:{number}: {target}: {problem}")
    assert broken == []


def test_no_file_of_the_repository_refers_to_the_handbook_folder_beside_it():
    referring = set()
    for name in _files():
        text = _text(ROOT / name)
        if text is not None and HANDBOOK in text:
            referring.add(name)
    assert referring == set()


def test_the_licence_is_the_mit_licence_that_pyproject_declares():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    licence = (ROOT / "LICENSE").read_text()
    assert project["license"] == "MIT"
    assert licence.startswith("MIT License\n\nCopyright (c) 2026 the mentalsim authors\n")
    assert 'THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND' in licence


def test_every_mentalsim_variable_the_code_reads_is_in_the_settings_table():
    """One place tells a user every variable: mentalsim.factory.settings' table."""
    table = (ROOT / "shared/mentalsim/factory/settings.py").read_text().split('"""')[1]
    documented = set(re.findall(r"MENTALSIM_[A-Z_]*[A-Z]", table))
    for stem, _, last in re.findall(
        r"``(MENTALSIM_[A-Z]+)_([A-Z_]+)``, ``\.\.\._([A-Z_]+)``", table
    ):
        documented.add(f"{stem}_{last}")  # ``MENTALSIM_API_HOST``, ``..._PORT``
    read = {
        name
        for root in ("shared", "services")
        for path in (ROOT / root).rglob("*.py")
        for name in re.findall(r"MENTALSIM_[A-Z_]*[A-Z]", path.read_text())
    }
    assert sorted(read - documented) == []


def _long_functions(root: Path, directories, limit: int) -> list[str]:
    """``path:line name (lines)`` of each function in the ``.py`` files under ``directories``
    of ``root`` (outside ``LONG_FUNCTION_EXEMPT``), nested ones included, longer than ``limit``
    lines from its ``def`` to the end of its body (decorators excluded)."""
    exempt = tuple(f"{directory}/" for directory in LONG_FUNCTION_EXEMPT)
    long = []
    for path in sorted(p for directory in directories for p in (root / directory).rglob("*.py")):
        name = path.relative_to(root).as_posix()
        if name.startswith(exempt):
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=name)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > limit:
                    long.append(f"{name}:{node.lineno} {node.name} ({lines} lines)")
    return long


def test_no_function_outside_the_migrations_is_longer_than_80_lines():
    assert _long_functions(ROOT, SHORT_FUNCTION_DIRECTORIES, MAX_FUNCTION_LINES) == []


def test_the_length_check_counts_from_def_to_the_end_of_the_body_and_skips_the_migrations(
    tmp_path,
):
    body = "".join(f"    x{k} = {k}\n" for k in range(80))
    code = f"@decorator\ndef long():\n{body}\n\ndef short():\n    pass\n"
    migrations = tmp_path / LONG_FUNCTION_EXEMPT[0]
    migrations.mkdir(parents=True)
    (tmp_path / "shared" / "long.py").write_text(code)
    (migrations / "0001_long.py").write_text(code)
    assert _long_functions(tmp_path, ["shared"], 80) == ["shared/long.py:2 long (81 lines)"]
    assert _long_functions(tmp_path, ["shared"], 81) == []
