#!/usr/bin/env python3
"""Checks the built sdist and wheel of apprentice-client (``ci.sh`` runs it after the build).

::

    python scripts/check_dist.py dist/

``dist/`` must hold exactly one ``apprentice_client-*.tar.gz`` and one
``apprentice_client-*.whl``. Both must ship the ``py.typed`` marker and every stub that
``scripts/generate_stubs.py`` wrote into ``src/apprentice_client/_proto/`` (the wheel under
``apprentice_client/_proto/``, the sdist under ``src/apprentice_client/_proto/``), and the sdist
must not need the repository's ``proto/`` folder (it holds no ``.proto`` file and no
``setup.py``). Prints what it checked; exits 1 naming what is missing.
"""

from __future__ import annotations

import argparse
import sys
import tarfile
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent  # clients/python
STUBS = HERE / "src" / "apprentice_client" / "_proto"


def expected_stubs() -> list[str]:
    """The generated files, relative to the package (``_proto/NAME``), as the script wrote them."""
    names = sorted(p.name for p in STUBS.iterdir() if p.suffix in (".py", ".pyi"))
    if not any(name.endswith("_pb2_grpc.py") for name in names):
        raise SystemExit(f"check_dist.py: no stubs in {STUBS}; run scripts/generate_stubs.py first")
    return [f"_proto/{name}" for name in names]


def only(folder: Path, pattern: str) -> Path:
    found = sorted(folder.glob(pattern))
    if len(found) != 1:
        raise SystemExit(f"check_dist.py: expected one {pattern} in {folder}, found {[p.name for p in found]}")
    return found[0]


def missing(names: set[str], prefix: str, wanted: list[str]) -> list[str]:
    return [prefix + w for w in wanted if prefix + w not in names]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dist", type=Path, help="the folder holding the sdist and the wheel")
    args = parser.parse_args(argv)
    wanted = ["py.typed", "__init__.py", *expected_stubs()]
    problems = []

    wheel = only(args.dist, "apprentice_client-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        in_wheel = set(archive.namelist())
    problems += [f"{wheel.name} lacks {m}" for m in missing(in_wheel, "apprentice_client/", wanted)]

    sdist = only(args.dist, "apprentice_client-*.tar.gz")
    with tarfile.open(sdist) as archive:
        members = archive.getnames()
    root = members[0].split("/", 1)[0]
    in_sdist = {m.split("/", 1)[1] for m in members if "/" in m}
    problems += [f"{sdist.name} lacks {m}" for m in missing(in_sdist, "src/apprentice_client/", wanted)]
    problems += [f"{sdist.name} holds {m}" for m in sorted(in_sdist) if m.endswith(".proto") or m == "setup.py"]
    if "pyproject.toml" not in in_sdist:
        problems.append(f"{sdist.name} lacks pyproject.toml")

    if problems:
        for problem in problems:
            print(f"check_dist.py: {problem}", file=sys.stderr)
        return 1
    stubs = len(wanted) - 2
    print(f"{wheel.name}: py.typed and the {stubs} generated _proto files under apprentice_client/")
    print(f"{sdist.name}: the same under {root}/src/apprentice_client/, no .proto needed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
