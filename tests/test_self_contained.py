"""The repository stands on its own: nothing in it points at documents a user of it does
not have (the project's private spec and field notes, or a folder beside the checkout).
What the code relies on is written in docs/ (model.md, design.md, drone.md,
platform-notes.md, thesis.md) and cited there."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# built from parts so that this file does not match itself
_WORD = "SP" + "EC"
FORBIDDEN = re.compile(
    rf'(?<!["\w]){_WORD}(?![\w"])'          # the spec by name (argparse's metavar="..." is not)
    r"|" + "FIELD" + r"-NOTES"               # the field notes
    r"|\.\./" + "shared")                    # the folder beside the checkout


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.split()
    files = []
    for name in out:
        p = REPO / name
        if p.suffix in {".npz", ".png", ".flight", ".mcap", ".key"} or not p.is_file():
            continue
        files.append(p)
    return files


def test_no_citation_points_outside_the_repository():
    hits = []
    files = _tracked_text_files()
    assert len(files) > 100  # the walk saw the repository, not an empty list
    for p in files:
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if FORBIDDEN.search(line):
                hits.append(f"{p.relative_to(REPO)}:{i}: {line.strip()[:100]}")
    assert not hits, "citations of documents outside the repository:\n" + "\n".join(hits)


def test_the_pattern_finds_what_it_must():
    assert FORBIDDEN.search("as in " + _WORD + " §5")
    assert FORBIDDEN.search("(" + "FIELD" + "-NOTES)")
    assert FORBIDDEN.search("see ../" + "shared/docs")
    assert not FORBIDDEN.search('p.add_argument("--faults", metavar="' + _WORD + '")')
    assert not FORBIDDEN.search(_WORD + "IAL")
