"""Regenerate the committed Python stubs of the wire contract.

    python proto/generate.py            # rewrites dmg/v1/dmg_pb2{,_grpc}.py{,i}

The contract is ``proto/dmg/v1/dmg.proto`` (package ``dmg.v1``), compiled with ``-I proto`` so
the descriptor's file name is ``dmg/v1/dmg.proto`` (what reflection and other languages see).
``protoc`` writes Python modules whose imports follow that path (``from dmg.v1 import ...``),
so the stubs live where that import resolves as written: the subpackage ``dmg.v1`` of the
library (``dmg/v1/``). Nothing is rewritten. Only the wire layer (:mod:`dmg.wire`), the server
and the clients import them; the import contract keeps the core layers free of protobuf and
gRPC.

``tests/test_proto.py`` regenerates into a temporary folder and fails when the committed stubs
differ, so edit the ``.proto`` and rerun this module; never edit the stubs by hand.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
PROTO_ROOT = REPO / "proto"
PROTO_FILES = ("dmg/v1/dmg.proto",)
GEN_ROOT = REPO
STUB_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def generate(out_root: Path) -> list[Path]:
    """Compile the contract into ``out_root/dmg/v1/`` and return the stub paths written.

    ``out_root`` plays the role of the repository root (the stubs land in ``dmg/v1/``).
    """
    import grpc_tools
    from grpc_tools import protoc  # dev dependency: only needed to regenerate

    out_root = Path(out_root)
    with tempfile.TemporaryDirectory() as tmp:
        include = Path(grpc_tools.__file__).parent / "_proto"
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *PROTO_FILES,
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed: {' '.join(args)}")
        written = []
        for src in sorted(Path(tmp).rglob("*")):
            if not src.is_file() or not src.name.endswith(STUB_SUFFIXES):
                continue
            dst = out_root / src.relative_to(tmp)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(src.read_text())
            written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=GEN_ROOT, help="output package root")
    args = p.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
