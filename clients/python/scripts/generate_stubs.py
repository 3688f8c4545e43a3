#!/usr/bin/env python3
"""Generates the gRPC stubs of ``apprentice_client`` from apprentice's protos.

::

    python scripts/generate_stubs.py                    # from clients/python
    python scripts/generate_stubs.py --proto-dir DIR    # DIR holds apprentice/v1/*.proto

It needs ``grpcio-tools`` (protoc and the gRPC plugin) and ``mypy-protobuf`` (the ``.pyi``
type stubs), both pinned in ``ci.sh``, and writes ``src/apprentice_client/_proto/``:
``NAME_pb2.py`` (messages), ``NAME_pb2_grpc.py`` (service stubs) and their typed
``NAME_pb2.pyi`` and ``NAME_pb2_grpc.pyi`` for every ``apprentice/v1/NAME.proto``, and an
``__init__.py``, replacing what an earlier run wrote. The folder is
ignored by git; hatchling ships it in the sdist and the wheel (``artifacts`` in
``pyproject.toml``), so both build and install without the protos or grpcio-tools.

The protos are read from ``--proto-dir``, else ``$APPRENTICE_PROTO_DIR``, else the
repository's ``proto/`` folder (``../../proto`` from ``clients/python``).

How the imports come out right
------------------------------
protoc names the Python module of a ``.proto`` after its import path: the protos import each
other as ``"apprentice/v1/types.proto"``, so their stubs would say ``from apprentice.v1 import
types_pb2`` and need a top-level ``apprentice`` package. The stubs live in
``apprentice_client._proto`` instead, so they clash with nothing. A ``-I`` mapping cannot
express that (the imports inside the protos would still name ``apprentice/v1/...``, and the
same file under two import paths is defined twice), and copying the protos under another
folder would mean editing their ``import`` lines. So the script does the rename on the parsed
protos rather than on text:

1. protoc parses the protos into a ``FileDescriptorSet`` (with comments, for the docstrings);
2. each file's ``name`` and ``dependency`` entries ``apprentice/v1/NAME.proto`` become
   ``apprentice_client/_proto/NAME.proto`` (the proto ``package``, hence every message and
   service name on the wire such as ``/apprentice.v1.Runs/CreateRun``, is untouched);
3. protoc generates the stubs from that set (``--descriptor_set_in``), so every import it
   writes is ``from apprentice_client._proto import ...``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent  # clients/python
PACKAGE = "apprentice_client._proto"
DEFAULT_OUT = HERE / "src" / "apprentice_client" / "_proto"
#: The import path prefix of the protos (their folder under the proto root).
PROTO_PREFIX = "apprentice/v1/"
#: The same prefix once renamed: the package the stubs are imported from.
STUB_PREFIX = PACKAGE.replace(".", "/") + "/"
GENERATED_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py", "_pb2_grpc.pyi")
INIT = '"""gRPC stubs generated from proto/apprentice/v1 by scripts/generate_stubs.py."""\n'


def find_proto_root(explicit: Path | None) -> Path:
    """The folder that holds ``apprentice/v1/*.proto``."""
    candidates = []
    if explicit is not None:
        candidates.append(explicit)
    elif os.environ.get("APPRENTICE_PROTO_DIR"):
        candidates.append(Path(os.environ["APPRENTICE_PROTO_DIR"]))
    else:
        candidates.append(HERE.parent.parent / "proto")
    for root in candidates:
        if any((root / PROTO_PREFIX).glob("*.proto")):
            return root.resolve()
    tried = ", ".join(str(c) for c in candidates)
    raise SystemExit(
        f"generate_stubs.py: no {PROTO_PREFIX}*.proto under {tried}; "
        "run it from the repository or pass --proto-dir (or set APPRENTICE_PROTO_DIR)"
    )


def protoc(args: list[str]) -> None:
    from grpc_tools import protoc as grpc_protoc

    if grpc_protoc.main(["grpc_tools.protoc", *args]) != 0:
        raise SystemExit(f"generate_stubs.py: grpc_tools.protoc failed: {' '.join(args)}")


def plugin(name: str) -> str:
    """``--plugin=NAME=PATH`` for a protoc plugin installed beside this interpreter or on PATH."""
    here = Path(sys.executable).parent
    found = shutil.which(name, path=os.pathsep.join([str(here), os.environ.get("PATH", "")]))
    if found is None:
        raise SystemExit(f"generate_stubs.py: no {name} (pip install mypy-protobuf)")
    return f"--plugin={name}={found}"


def renamed(name: str) -> str:
    """``apprentice/v1/NAME.proto`` -> ``apprentice_client/_proto/NAME.proto``."""
    if name.startswith(PROTO_PREFIX):
        return STUB_PREFIX + name[len(PROTO_PREFIX) :]
    return name


def generate(proto_root: Path, out: Path) -> list[Path]:
    """Writes the stubs of every ``proto_root/apprentice/v1/*.proto`` into ``out``."""
    try:
        import grpc_tools
        from google.protobuf import descriptor_pb2
    except ImportError:
        raise SystemExit("generate_stubs.py: needs grpcio-tools (pip install grpcio-tools)") from None

    sources = sorted(PROTO_PREFIX + p.name for p in (proto_root / PROTO_PREFIX).glob("*.proto"))
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory(prefix="apprentice-stubs-") as scratch_dir:
        scratch = Path(scratch_dir)
        parsed = scratch / "parsed.binpb"
        protoc(
            [
                f"-I{proto_root}",
                f"-I{well_known}",
                "--include_imports",
                "--include_source_info",
                f"--descriptor_set_out={parsed}",
                *sources,
            ]
        )
        files = descriptor_pb2.FileDescriptorSet.FromString(parsed.read_bytes())
        for file in files.file:
            file.name = renamed(file.name)
            file.dependency[:] = [renamed(d) for d in file.dependency]
        moved = scratch / "renamed.binpb"
        moved.write_bytes(files.SerializeToString())

        generated = scratch / "out"
        generated.mkdir()
        protoc(
            [
                f"--descriptor_set_in={moved}",
                plugin("protoc-gen-mypy"),
                plugin("protoc-gen-mypy_grpc"),
                f"--python_out={generated}",
                f"--grpc_python_out={generated}",
                # mypy-protobuf's plugins: typed stubs of the messages and of the services.
                f"--mypy_out=quiet:{generated}",
                f"--mypy_grpc_out=quiet:{generated}",
                *(renamed(s) for s in sources),
            ]
        )

        out.mkdir(parents=True, exist_ok=True)
        for old in out.iterdir():
            if old.name.endswith(GENERATED_SUFFIXES):
                old.unlink()
        written = []
        for path in sorted((generated / STUB_PREFIX).iterdir()):
            if path.name.endswith(GENERATED_SUFFIXES):
                target = out / path.name
                target.write_bytes(path.read_bytes())
                written.append(target)
    init = out / "__init__.py"
    init.write_text(INIT)
    return [init, *written]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--proto-dir", type=Path, help="the folder holding apprentice/v1/*.proto")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"default: {DEFAULT_OUT}")
    parser.add_argument("-v", "--verbose", action="store_true", help="name every file written")
    args = parser.parse_args(argv)
    root = find_proto_root(args.proto_dir)
    written = generate(root, args.out)
    for path in written if args.verbose else []:
        print(f"wrote {path}")
    print(f"generate_stubs.py: {len(written)} files in {args.out} from {root / PROTO_PREFIX}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
