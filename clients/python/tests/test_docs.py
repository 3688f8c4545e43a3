"""The walkthroughs of the docs run as written: the shell blocks marked
``<!-- walkthrough: NAME -->`` (or ``<!-- walkthrough: NAME after OTHER -->``) in README.md and
docs/*.md, in order, in one bash with ``-euo pipefail``, against the server binary.

What the test changes is only what a reader's machine has and CI's has not: ``cargo build
--release`` is already done (the test's ``target/release/apprentice`` is the binary ``cargo
test`` built), and the data folder is a fresh temporary one. The walkthroughs use the ports
they document (gRPC 50051, HTTP 8080), so the test skips if either is taken. The ``# →``
comments show what a command prints: the test checks that each JSON one was printed (``…``
stands for any value, or any text inside a string).
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
from pathlib import Path

import pytest

from conftest import REPO

MARKER = re.compile(
    r"<!-- walkthrough: (?P<name>[\w-]+)(?: after (?P<after>[\w-]+))?(?: \([^)]*\))? -->\n"
    r"```sh\n(?P<body>.*?)```",
    re.S,
)
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def walkthroughs() -> dict[str, tuple[str | None, list[str], str]]:
    """Each walkthrough's name: the one it goes on from, its blocks in order, where it is."""
    found: dict[str, tuple[str | None, list[str], str]] = {}
    for doc in DOCS:
        for match in MARKER.finditer(doc.read_text()):
            name, after = match["name"], match["after"]
            previous = found.get(name)
            if previous and previous[2] != doc.name:
                raise AssertionError(f"walkthrough {name} is in {previous[2]} and {doc.name}")
            blocks = previous[1] if previous else []
            blocks.append(match["body"])
            found[name] = (after or (previous[0] if previous else None), blocks, doc.name)
    return found


def script(name: str, found: dict[str, tuple[str | None, list[str], str]]) -> str:
    after, blocks, _ = found[name]
    before = script(after, found) if after else ""
    return before + "".join(blocks)


def expected_outputs(blocks: list[str]) -> list[dict[str, object]]:
    """The JSON objects the ``# → {...}`` comments show."""
    shown = []
    for line in "".join(blocks).splitlines():
        match = re.match(r"\s*# → (\{.*\})\s*$", line)
        if match:
            # A bare … stands for any value; inside a string, for any text.
            shown.append(json.loads(re.sub(r'(?<!["\w-])…(?![\w"])', '"…"', match[1])))
    return shown


def shows(shown: object, printed: object) -> bool:
    """Whether ``printed`` is what ``shown`` shows, … matching anything."""
    if shown == "…":
        return True
    if isinstance(shown, str) and "…" in shown:
        pattern = ".*".join(re.escape(part) for part in shown.split("…"))
        return isinstance(printed, str) and re.fullmatch(pattern, printed, re.S) is not None
    if isinstance(shown, dict):
        if not isinstance(printed, dict) or shown.keys() != printed.keys():
            return False
        return all(shows(value, printed[key]) for key, value in shown.items())
    if isinstance(shown, list):
        if shown == ["…"]:
            return isinstance(printed, list)
        return isinstance(printed, list) and len(shown) == len(printed) and all(map(shows, shown, printed))
    return shown == printed


def port_taken(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


FOUND = walkthroughs()


def test_the_docs_have_their_walkthroughs() -> None:
    assert {"readme", "server", "labeling"} <= set(FOUND), sorted(FOUND)


@pytest.mark.parametrize("name", sorted(FOUND))
def test_a_walkthrough_runs_as_written(name: str, binary: Path, tmp_path: Path) -> None:
    if port_taken(50051) or port_taken(8080):
        pytest.skip("the walkthroughs use ports 50051 and 8080, and one is taken")
    release = tmp_path / "target" / "release"
    release.mkdir(parents=True)
    (release / "apprentice").symlink_to(binary)
    body = script(name, FOUND)
    prelude = (
        # `cargo build --release` is done: target/release/apprentice is the binary under test.
        'cargo() { [ "$*" = "build --release" ] || { echo "unexpected: cargo $*" >&2; return 1; }; }\n'
        # Whatever the walkthrough left running (the server, its workers) stops with it.
        "trap 'kill $(jobs -p) 2>/dev/null; wait' EXIT\n"
    )
    done = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", prelude + body],
        cwd=tmp_path,
        env={"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": str(tmp_path), "RUST_LOG": "warn"},
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, f"{name} failed:\n--- stdout\n{done.stdout}\n--- stderr\n{done.stderr[-4000:]}"
    printed = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    for shown in expected_outputs(FOUND[name][1]):
        assert any(shows(shown, p) for p in printed), f"{name}: the docs show {shown}; it printed:\n{done.stdout}"
