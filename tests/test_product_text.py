"""The product speaks of what it is, not of how it was made: no numbered work items in any file, a short README."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: Numbered development steps and work items, review sections, and clock stamps of a work log. (Spelt with
#: ``\s`` where a literal space would let this file match its own pattern.)
DEVELOPMENT_HISTORY = re.compile(
    r"sessions? [0-9]|\(session [0-9]|since\ssession|issue [0-9]+|review\s§"
    r"|\b[0-9]{2}:[0-9]{2}(–[0-9]{2}:[0-9]{2})?\sUTC",
    re.IGNORECASE,
)
README_MAX_LINES = 250


def _project_files() -> list[Path]:
    """Every file git tracks or would track (untracked but not ignored), that exists."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the file list comes from git")
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=REPO,
                            capture_output=True, check=True, timeout=60).stdout.decode()
    return [REPO / name for name in listed.split("\0") if name and (REPO / name).is_file()]


def _text(path: Path) -> str | None:
    """The file's text, or None for a binary file (a NUL byte in its first 8 kB, as grep -I decides)."""
    data = path.read_bytes()
    if b"\0" in data[:8192]:
        return None
    return data.decode("utf-8", errors="replace")


def test_no_file_speaks_of_numbered_development_steps():
    # Execute
    hits = []
    for path in _project_files():
        text = _text(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            match = DEVELOPMENT_HISTORY.search(line)
            if match:
                hits.append(f"{path.relative_to(REPO)}:{number}: {match.group(0)!r}")

    # Assert
    assert not hits, "development history in the product (say what a thing is instead):\n" + "\n".join(hits)


def test_the_pattern_finds_what_it_is_for():
    # the test above can only fail if the pattern matches these (built from parts, so this file stays clean)
    session, issue, review = "session", "issue", "review"
    for line in (f"measured in {session} 12", f"({session} 3)", f"{session}s 1-21", f"since {session}",
                 f"{issue.title()} 12, item 4", f"{review} §6", "run 10:28–10:45 " + "UTC", "at 00:25 " + "UTC"):
        assert DEVELOPMENT_HISTORY.search(line), line
    for line in ("a pytest session", "Flower's SuperExec runs in a session of its own", "no issue here",
                 "/tmp/ray/session_latest/logs", "the 12:00 train"):
        assert not DEVELOPMENT_HISTORY.search(line), line


def test_readme_is_a_short_front_door():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, more than {README_MAX_LINES}"
