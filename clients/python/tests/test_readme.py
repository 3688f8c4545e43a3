"""The README's "connect a Python simulator in ten lines" works as written."""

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
    match = re.search(r"<!-- snippet: ten-lines[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "the README lost its ten-line snippet"
    return match.group(1)


def test_the_snippet_has_at_most_ten_lines() -> None:
    assert len(snippet().rstrip("\n").splitlines()) <= 10


def test_the_ten_line_snippet_trains_a_policy_that_pushes_the_right_way(server: LocalServer, tmp_path: Path) -> None:
    script = tmp_path / "ten_lines.py"
    script.write_text(snippet())
    env = {**os.environ, "APPRENTICE_ADDRESS": server.grpc_address, "APPRENTICE_TOKEN": ADMIN_TOKEN}
    done = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "1", done.stdout


def test_the_repository_readme_shows_the_same_snippet() -> None:
    main = Path(__file__).resolve().parents[3] / "README.md"
    if not main.is_file():
        pytest.skip("not inside the repository (an sdist)")
    assert snippet() in main.read_text(), "README.md's ten lines differ from clients/python/README.md's"
