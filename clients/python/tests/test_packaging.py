"""The package as users install it: gymnasium is an optional extra, never imported by it."""

from __future__ import annotations

import subprocess
import sys


def test_the_package_and_its_worker_import_without_gymnasium() -> None:
    # `sys.modules[name] = None` makes any import of gymnasium fail, as on a machine without it.
    code = (
        "import sys\n"
        "sys.modules['gymnasium'] = None\n"
        "import apprentice_client, apprentice_client.worker, apprentice_client.aio\n"
        "print('ok')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
