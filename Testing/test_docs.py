"""What a newcomer reads first: a README that fits on a screen, whose two commands are CI's, whose
examples name files that exist, and whose links (and the docs' links) lead somewhere."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "DEVELOPERS.md"]


def _anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def test_readme_fits_on_a_screen_and_opens_with_the_two_commands():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    blocks = re.findall(r"```bash\n(.*?)```", readme, re.S)
    assert "chic-track demo" in blocks[0] and "pip install -e ." in blocks[0]
    lines = [line.split("#")[0].strip() for line in blocks[1].splitlines() if line.strip()]
    assert lines[-1] == "python -m pytest -q Testing"
    # the lint, the type check and the tests are CI's own commands (the first line sets up)
    ci_lines = {line.strip() for line in (ROOT / ".ci/run").read_text().splitlines()}
    commands = [c.strip() for line in lines[1:] for c in line.split("&&")]
    assert {"ruff check .", "mypy"} <= set(commands) and set(commands) <= ci_lines, commands


def test_the_readmes_examples_name_files_that_exist():
    readme = (ROOT / "README.md").read_text()
    code = "\n".join(re.findall(r"```(?:bash|python)\n(.*?)```", readme, re.S))
    paths = set(re.findall(r"(?:CHICTracking|Testing|docs)/[\w./-]+\.\w+", code))
    assert paths, "the examples name no file of the repository"
    assert [p for p in paths if not (ROOT / p).exists()] == []


def test_every_link_in_the_docs_leads_somewhere():
    broken = []
    for doc in DOCS:
        text = doc.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            linked = (doc.parent / path).resolve() if path else doc
            if not linked.exists():
                broken.append(f"{doc.name}: {target} (no such file)")
            elif anchor and linked.suffix == ".md":
                anchors = {_anchor(h) for h in re.findall(r"^#+ (.+)$", linked.read_text(), re.M)}
                if anchor not in anchors:
                    broken.append(f"{doc.name}: {target} (no such heading)")
    assert broken == []
