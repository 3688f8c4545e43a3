"""Build hook: generate the gRPC stubs from apprentice's protos while the package is built.

The protos live in the repository's ``proto/`` folder (``../../proto`` from here). They are
found, in this order, in:

1. ``$APPRENTICE_PROTO_DIR``, for builds from anywhere else;
2. ``./proto``, which ``sdist`` fills with a copy, so an sdist builds on its own;
3. ``../../proto``, the repository (a ``pip install clients/python`` builds in place).

``grpc_tools.protoc`` writes ``apprentice/v1/*_pb2.py`` (and ``.pyi``, ``_pb2_grpc.py``), whose
imports name the top-level package ``apprentice.v1``; they are rewritten to
``apprentice_client._proto`` so the stubs live inside this package and clash with nothing.
Nothing generated is committed (see ``.gitignore``).
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

from setuptools import Command, setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
PACKAGE = "apprentice_client"
PROTO_PACKAGE = f"{PACKAGE}._proto"
PROTO_NAMES = ("types", "runs", "rollouts", "policies", "rewards")


def proto_root() -> Path:
    """The folder that holds ``apprentice/v1/*.proto``."""
    candidates = []
    if os.environ.get("APPRENTICE_PROTO_DIR"):
        candidates.append(Path(os.environ["APPRENTICE_PROTO_DIR"]))
    candidates += [HERE / "proto", HERE.parent.parent / "proto"]
    for root in candidates:
        if (root / "apprentice" / "v1" / "types.proto").is_file():
            return root.resolve()
    tried = ", ".join(str(c) for c in candidates)
    raise RuntimeError(
        f"apprentice's protos (apprentice/v1/*.proto) were not found; tried {tried}. "
        "Build from the repository (clients/python) or set APPRENTICE_PROTO_DIR."
    )


def generate(out_dir: Path) -> list[Path]:
    """Runs protoc on the protos and writes the stubs into ``out_dir/apprentice_client/_proto``."""
    from grpc_tools import protoc  # a build requirement (pyproject.toml)
    import grpc_tools

    root = proto_root()
    target = out_dir / PACKAGE / "_proto"
    target.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        well_known = Path(grpc_tools.__file__).parent / "_proto"
        files = [str(root / "apprentice" / "v1" / f"{name}.proto") for name in PROTO_NAMES]
        args = [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{well_known}",
            f"--python_out={scratch}",
            f"--pyi_out={scratch}",
            f"--grpc_python_out={scratch}",
            *files,
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {root}")
        written = []
        for source in sorted((Path(scratch) / "apprentice" / "v1").iterdir()):
            if source.suffix not in (".py", ".pyi"):
                continue
            text = source.read_text()
            text = re.sub(
                r"^from apprentice\.v1 import ", f"from {PROTO_PACKAGE} import ", text, flags=re.M
            )
            text = re.sub(r"^import apprentice\.v1\.", f"import {PROTO_PACKAGE}.", text, flags=re.M)
            destination = target / source.name
            destination.write_text(text)
            written.append(destination)
    init = target / "__init__.py"
    init.write_text('"""gRPC stubs generated from proto/apprentice/v1 at build time."""\n')
    written.append(init)
    return written


class BuildWithProtos(build_py):
    """``build_py`` that also generates the stubs into the build folder (or, for editable
    installs, next to the sources)."""

    def run(self) -> None:
        super().run()
        generate(Path(self.build_lib))
        if getattr(self, "editable_mode", False):
            generate(HERE / "src")


class GenerateProtos(Command):
    """``python setup.py generate_protos``: write the stubs next to the sources (for development)."""

    description = "generate the gRPC stubs into src/apprentice_client/_proto"
    user_options: list = []

    def initialize_options(self) -> None:
        pass

    def finalize_options(self) -> None:
        pass

    def run(self) -> None:
        for path in generate(HERE / "src"):
            print(f"wrote {path.relative_to(HERE)}")


class SdistWithProtos(sdist):
    """``sdist`` that ships a copy of the protos, so the archive builds without the repository."""

    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        super().make_release_tree(base_dir, files)
        root = proto_root()
        destination = Path(base_dir) / "proto" / "apprentice" / "v1"
        destination.mkdir(parents=True, exist_ok=True)
        for name in PROTO_NAMES:
            shutil.copy2(root / "apprentice" / "v1" / f"{name}.proto", destination)


setup(
    cmdclass={
        "build_py": BuildWithProtos,
        "generate_protos": GenerateProtos,
        "sdist": SdistWithProtos,
    }
)
