"""The README's quick start (your gymnasium environment and your expert: BC against DAgger)
works as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from apprentice_client import LocalServer
from conftest import ADMIN_TOKEN

README = Path(__file__).resolve().parents[1] / "README.md"


def snippet() -> str:
    text = README.read_text()
    match = re.search(r"<!-- snippet: quick-start[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "the README lost its quick start"
    return match.group(1)


def test_the_quick_start_is_about_twenty_lines() -> None:
    assert len(snippet().rstrip("\n").splitlines()) <= 20


def test_the_quick_start_runs_and_dagger_beats_bc_on_the_same_budget(server: LocalServer, tmp_path: Path) -> None:
    script = tmp_path / "quick_start.py"
    script.write_text(snippet())
    env = {**os.environ, "APPRENTICE_ADDRESS": server.grpc_address, "APPRENTICE_TOKEN": ADMIN_TOKEN}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    returns = dict(re.findall(r"^(bc|dagger): best version \d+ returns (-?\d+)$", done.stdout, re.M))
    assert set(returns) == {"bc", "dagger"}, done.stdout
    assert int(returns["dagger"]) > int(returns["bc"]), done.stdout
    # The README shows what the runs print: the same seeds, the same numbers.
    output = r"<!-- snippet: quick-start[^>]*-->\s*```python\n.*?```.*?```\n(.*?)```"
    shown = re.search(output, README.read_text(), re.S)
    assert shown, "the README lost the quick start's output"
    assert done.stdout == shown.group(1), done.stdout


def test_the_repository_readme_shows_the_same_snippet() -> None:
    main = Path(__file__).resolve().parents[3] / "README.md"
    if not main.is_file():
        pytest.skip("not inside the repository (an sdist)")
    assert snippet() in main.read_text(), "README.md's quick start differs from clients/python/README.md's"
