"""Regenerate the Python code of the wire contract: `python proto/generate.py [OUT_DIR]`.

Compiles `proto/insight/v1/*.proto` with grpcio-tools (messages, `--pyi_out` typed stubs) and
mypy-protobuf (`--mypy_grpc_out`, typed service stubs) into `client/proto/insight/v1/`, the one
place both `insight_client` and `insight_server` import it from (package
`insight_client.proto.insight.v1`). protoc writes absolute imports (`from insight.v1 import ...`);
they are rewritten to the installed package path. `tests/server/test_codegen.py` regenerates into
a temporary folder and fails when the committed files differ (drift check).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"
DEFAULT_OUT = ROOT / "client" / "proto"
PACKAGE = "insight_client.proto"
# (folder, docstring) of each generated package's __init__.py.
INIT_DOCS = {
    ".": "Generated protobuf code of proto/ (do not edit; `python proto/generate.py`).",
    "insight": "Generated: proto package insight.",
    "insight/v1": "Generated: proto package insight.v1 (messages help_pb2, stubs help_pb2_grpc).",
}


def proto_files() -> list[Path]:
    return sorted((PROTO_ROOT / "insight").rglob("*.proto"))


def _rewrite_imports(text: str) -> str:
    # `from insight.v1 import x` / `import insight.v1.x` -> the installed package path.
    text = re.sub(r"^from insight\.", f"from {PACKAGE}.insight.", text, flags=re.M)
    return re.sub(r"^import insight\.", f"import {PACKAGE}.insight.", text, flags=re.M)


def generate(out: Path) -> list[Path]:
    """Write the generated package into `out` (replacing it); returns the files written."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO_ROOT}",
            f"--python_out={tmp}", f"--pyi_out={tmp}", f"--grpc_python_out={tmp}",
            f"--mypy_grpc_out={tmp}",
            *[str(p) for p in proto_files()],
        ]
        subprocess.run(cmd, check=True)
        if out.exists():
            shutil.rmtree(out)
        written = []
        for src in sorted(Path(tmp).rglob("*")):
            if src.is_file():
                dst = out / src.relative_to(tmp)
                dst.parent.mkdir(parents=True, exist_ok=True)
                dst.write_text(_rewrite_imports(src.read_text()))
                written.append(dst)
    for folder, doc in INIT_DOCS.items():
        init = out / folder / "__init__.py"
        init.write_text(f'"""{doc}"""\n')
        written.append(init)
    return sorted(written)


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_OUT
    for path in generate(target):
        print(path)
