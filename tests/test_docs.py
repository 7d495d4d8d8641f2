"""The code's pointers into the two documents still lead somewhere.

Comments and docstrings cite measurements as `README, "Section"` or `EXPERIMENTS.md,
"Paragraph"` (session 39 moved the session-by-session record out of the README). A pointer
whose name no longer appears in its document sends a reader nowhere, so each is checked.
"""
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = {"README": ROOT / "README.md", "EXPERIMENTS.md": ROOT / "EXPERIMENTS.md"}
# `README, "Name"`, `README "Name"` or `EXPERIMENTS.md, "Name"`, after line breaks are joined;
# a pointer may go on naming a paragraph inside the section: `EXPERIMENTS.md, "A", "B"`
POINTER = re.compile(r'\b(README|EXPERIMENTS\.md),? ((?:"[^"]+"(?:, )?)+)')


def joined(text: str) -> str:
    """Join wrapped comment and docstring lines, so a name broken over two lines reads whole."""
    return re.sub(r"\s*\n\s*(#\s*)?", " ", text)


def pointers(text: str) -> list[tuple[str, str]]:
    return [(doc, name) for doc, names in POINTER.findall(joined(text))
            for name in re.findall(r'"([^"]+)"', names)]


def test_pointers_are_found_in_wrapped_comments():
    text = '# trained worse (EXPERIMENTS.md, "What\n    # was tried"), so it is off\n'
    assert pointers(text) == [("EXPERIMENTS.md", "What was tried")]
    assert pointers('(README "Speed and memory")') == [("README", "Speed and memory")]
    assert pointers('(0.834; EXPERIMENTS.md, "Results in detail", "Half the\nbatch")') == [
        ("EXPERIMENTS.md", "Results in detail"), ("EXPERIMENTS.md", "Half the batch")]


def source_files() -> list[pathlib.Path]:
    return sorted(ROOT.glob("*.py")) + sorted((ROOT / "docs").glob("*.py"))


@pytest.fixture(scope="module")
def docs() -> dict[str, str]:
    """Each document's text with its whitespace collapsed, read once for all the files."""
    return {name: " ".join(p.read_text().split()) for name, p in DOCS.items()}


@pytest.mark.parametrize("path", source_files(), ids=lambda p: p.name)
def test_every_pointer_names_text_in_its_document(path, docs):
    missing = [(doc, name) for doc, name in pointers(path.read_text())
               if " ".join(name.split()) not in docs[doc]]
    assert not missing, f"{path.name} points to text its document no longer has: {missing}"


def test_the_readme_links_the_lab_notebook():
    assert "[EXPERIMENTS.md](EXPERIMENTS.md)" in DOCS["README"].read_text()
