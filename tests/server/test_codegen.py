"""Drift check: regenerating the wire code from proto/ gives exactly the committed files."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _generator():
    spec = importlib.util.spec_from_file_location("proto_generate", ROOT / "proto" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generated_code_matches_proto(tmp_path):
    gen = _generator()
    fresh = {p.relative_to(tmp_path): p.read_text() for p in gen.generate(tmp_path)}
    committed_root = ROOT / "client" / "proto"
    committed = {p.relative_to(committed_root): p.read_text()
                 for p in committed_root.rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert sorted(fresh) == sorted(committed), "run `python proto/generate.py` and commit the result"
    stale = [str(p) for p in fresh if fresh[p] != committed[p]]
    assert not stale, f"out of date: {stale}; run `python proto/generate.py`"


def test_generated_imports_are_package_relative():
    text = (ROOT / "client" / "proto" / "insight" / "v1" / "help_pb2_grpc.py").read_text()
    assert "from insight_client.proto.insight.v1 import help_pb2" in text
    assert "\nfrom insight.v1" not in text
