#!/usr/bin/env python3
"""Regenerate the `vln.v1` protobuf and gRPC modules shipped in `grvln._proto` from proto/.

    python clients/python/scripts/generate_proto.py          # rewrite the shipped modules
    python clients/python/scripts/generate_proto.py --check  # exit 1 if they differ from proto/

Needs grpcio-tools at the version pinned below (the generated code names the protobuf and
grpcio versions it needs, so another grpcio-tools writes other bytes). The generated gRPC
module imports the messages as `vln.v1`; that import is made relative so the modules live
inside the package and never clash with a user's own `vln` stubs on the path.
"""

from __future__ import annotations

import argparse
import difflib
import sys
import tempfile
from pathlib import Path

# The grpcio-tools that wrote the shipped modules: its gencode needs protobuf >= 6.31.1 and
# grpcio >= 1.76.0, both of which still support Python 3.9 (pyproject.toml says so too).
GRPCIO_TOOLS_VERSION = "1.76.0"

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
PROTO_ROOT = REPO / "proto"
PROTO_FILE = "vln/v1/navigator.proto"
SHIPPED = HERE.parent / "src" / "grvln" / "_proto"
OUTPUTS = ("navigator_pb2.py", "navigator_pb2.pyi", "navigator_pb2_grpc.py")


def generate(out: Path) -> dict[str, str]:
    """Runs protoc (grpcio-tools) on proto/ into `out`; returns each output's text."""
    try:
        import grpc_tools
        from grpc_tools import protoc
    except ImportError:
        sys.exit(f"needs grpcio-tools=={GRPCIO_TOOLS_VERSION}: pip install grpcio-tools=={GRPCIO_TOOLS_VERSION}")
    from importlib.metadata import version

    have = version("grpcio-tools")
    if have != GRPCIO_TOOLS_VERSION:
        sys.exit(f"grpcio-tools {have} is installed; the shipped modules come from {GRPCIO_TOOLS_VERSION}")
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out}",
        f"--pyi_out={out}",
        f"--grpc_python_out={out}",
        PROTO_FILE,
    ]
    if protoc.main(args) != 0:
        sys.exit("protoc failed on " + PROTO_FILE)
    texts = {}
    for name in OUTPUTS:
        text = (out / "vln" / "v1" / name).read_text()
        texts[name] = text.replace("from vln.v1 import navigator_pb2", "from . import navigator_pb2")
    return texts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        texts = generate(Path(tmp))
    stale = []
    for name, text in texts.items():
        path = SHIPPED / name
        old = path.read_text() if path.exists() else ""
        if old == text:
            continue
        stale.append(name)
        if args.check:
            diff = difflib.unified_diff(old.splitlines(), text.splitlines(), str(path), "from proto/", lineterm="")
            print("\n".join(list(diff)[:40]))
        else:
            path.write_text(text)
    if args.check and stale:
        print(f"stale: {', '.join(stale)}; run {Path(__file__).name} to regenerate", file=sys.stderr)
        return 1
    if not args.check:
        print(f"wrote {len(stale)} of {len(texts)} modules into {SHIPPED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
