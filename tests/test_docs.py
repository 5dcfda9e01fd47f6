"""The front door and the manual: a short README whose first two commands set up and run
the demo and the tests, a command reference that matches ``--help``, no pointer into
files that do not ship, and a site that builds without warnings."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _gen():
    spec = importlib.util.spec_from_file_location("gen_reference", DOCS / "gen_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_is_short_and_opens_with_the_two_commands() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) < 250
    blocks = re.findall(r"^    (\S.*)$", text, flags=re.M)
    assert blocks[0].startswith("python3 -m venv .venv && .venv/bin/pip install -e . &&")
    assert "reachaudit demo" in blocks[0]
    assert blocks[1].endswith(".venv/bin/python -m pytest") and "'.[test]'" in blocks[1]


@pytest.mark.parametrize("name", sorted(_gen().PAGES))
def test_each_reference_page_carries_its_commands_current_help(name: str) -> None:
    gen = _gen()
    path = DOCS / "reference" / f"{name}.md"
    assert path.read_text() == gen.page(name, path.read_text()), (
        f"{path} differs from --help: run python docs/gen_reference.py"
    )


def test_no_user_document_points_into_files_that_do_not_ship() -> None:
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS.rglob("*.md")]
    for page in pages:
        text = page.read_text()
        assert "../shared" not in text and "shared/spec" not in text, page
        for target in re.findall(r"\]\(([^)#\s]+)", text):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page}: broken link {target}"


def test_the_user_docs_name_no_issue_numbers() -> None:
    for page in [ROOT / "README.md", *DOCS.rglob("*.md")]:
        assert not re.search(r"\bissues? \d+", page.read_text()), page


def test_the_site_builds_without_warnings(tmp_path: Path) -> None:
    pytest.importorskip("mkdocs", reason="no docs extra: pip install -e '.[docs]'")
    pytest.importorskip("material", reason="mkdocs-material is not installed")
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                          env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"},
                          timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / "site" / "concepts" / "index.html").exists()
