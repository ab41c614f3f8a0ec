"""The repository stands on its own: every file it cites is in it, and every cited section of its docs
exists. Fails on a reference to material outside the repository (a research note, a design file), on a
path in the code, scenarios or docs that names no file here, on ``docs/X.md §N`` where X has no section
N, and on a Markdown link that leads nowhere."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TEXT = (".py", ".toml", ".md", ".sh", ".yml", ".yaml", ".json5", ".xml", ".txt", "Dockerfile", "run")
SKIP = {"fcswarm/protocol/dialect/fcswarm_v20.py"}  # generated from the dialect XML by mavgen
OUTSIDE = re.compile(r"research/\w+\.md|\bDESIGN\s*(?:§|\.md)|\bshared/(?:paper|research)|\.\./shared\b")
PATH = re.compile(
    r"(?<![\w/.-])((?:docs|deploy|fcswarm|agent|planner|simworld|hwbridge|tests|\.ci)/[\w./-]*"
    r"\.(?:md|py|toml|sh|yml|json5|xml|png|txt))(?![\w])"
)
SECTION = re.compile(r"(docs/[\w-]+\.md)`{0,2}\s+§\s?(\d+(?:\.\d+)*)")
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")


def _files() -> list[Path]:
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    return [
        ROOT / f
        for f in sorted(set(listed))
        if f not in SKIP
        and f.endswith(TEXT)
        and (ROOT / f).is_file()
        and not f.startswith("tests/unit/test_references")
    ]


def _sections(doc: Path) -> set[str]:
    heads = re.findall(r"^#{1,6}\s+§?(\d+(?:\.\d+)*)[.\s]", doc.read_text(encoding="utf-8"), re.M)
    out = set(heads)
    for h in heads:  # §3 exists once §3.1 does
        parts = h.split(".")
        out |= {".".join(parts[:i]) for i in range(1, len(parts))}
    return out


FILES = _files()


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_reference_points_inside_the_repository(path):
    text = path.read_text(encoding="utf-8", errors="replace")
    problems = [f"outside the repository: {m.group(0)!r}" for m in OUTSIDE.finditer(text)]
    for m in PATH.finditer(text):
        target = m.group(1).rstrip(".")
        if any(c in target for c in "*{<") or target.endswith("/"):
            continue  # a pattern or a folder, not a file
        if not (ROOT / target).exists():
            problems.append(f"no such file: {target}")
    for m in SECTION.finditer(text):
        doc, number = ROOT / m.group(1), m.group(2)
        if doc.is_file() and number not in _sections(doc):
            problems.append(f"{m.group(1)} has no section {number}")
    if path.suffix == ".md":
        for m in LINK.finditer(text):
            target = m.group(1)
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (path.parent / target).exists():
                problems.append(f"broken link: {target}")
    assert not problems, problems
