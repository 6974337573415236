"""Every cross-reference in the code and the docs names a file, and a section, that exists."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [
    p
    for pattern in (
        "sspn_ops/**/*.py",
        "csrc/**/*",
        "python/*.cpp",
        "tests/**/*.py",
        "tests/cpp/*.cpp",
        "benchmarks/*.py",
        "benchmarks/*.sh",
        "scripts/*.sh",
        "docs/*.md",
        "README.md",
        "benchmarks/NOTES.md",
        "setup.py",
        "pyproject.toml",
    )
    for p in ROOT.glob(pattern)
    if p.is_file() and p.name != Path(__file__).name
]
DOC = re.compile(r"\b(README|docs/[\w-]+\.md|benchmarks/NOTES\.md)(?:\.md)?(?:,\s*\"([^\"]+)\")?")
PATH = re.compile(
    r"(?<![\w/.])((?:docs|benchmarks|sspn_ops|csrc|tests|scripts|python)/[\w.\-/]*\w\.(?:md|txt|json|png|py|sh|cpp|h))\b"
)


def _headings(path: Path) -> set[str]:
    return {line.lstrip("#").strip() for line in path.read_text().splitlines() if line.startswith("#")}


def test_the_design_text_is_the_projects_own():
    assert (ROOT / "docs" / "design.md").is_file()
    cited = [str(p.relative_to(ROOT)) for p in SOURCES if "DESIGN.md" in p.read_text(errors="replace")]
    assert cited == [], f"cite docs/design.md, not a file outside the repository: {cited}"


def test_every_cited_file_and_section_exists():
    missing = []
    for src in SOURCES:
        text = src.read_text(errors="replace")
        for name, section in DOC.findall(text):
            target = ROOT / ("README.md" if name == "README" else name)
            if not target.is_file():
                missing.append(f"{src.relative_to(ROOT)}: {name}")
            elif section and section not in _headings(target):
                missing.append(f'{src.relative_to(ROOT)}: {name}, "{section}"')
        for path in PATH.findall(text):
            if not (ROOT / path).exists():
                missing.append(f"{src.relative_to(ROOT)}: {path}")
    assert missing == []
