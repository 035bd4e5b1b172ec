"""The wire checked: `buf lint` and `buf breaking` on proto/ (config: proto/buf.yaml).

`buf` comes from the `buf-bin` package in the dev extra; without it these tests are skipped.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
PROTO = ROOT / "proto"
HELP = "insight/v1/help.proto"

BUF = shutil.which("buf")
pytestmark = pytest.mark.skipif(BUF is None, reason="buf not installed (pip install buf-bin; dev extra)")

# Released protos the current one must stay wire- and JSON-compatible with:
# the first commit that added proto/insight/v1/help.proto
# (`git log --diff-filter=A --format=%h -- proto/insight/v1/help.proto`), and the last release
# before stateless episodes (which removed StepReply field 14 `replayed`, reserving it).
RELEASES = {"first-release": "8201f57", "before-stateless-episodes": "9d286d0"}

# What buf's STANDARD rules report on the released names, silenced in proto/buf.yaml's
# ignore_only. Frozen here so that the file-wide exceptions cannot hide a NEW finding.
KNOWN_FINDINGS = Counter({
    ("ENUM_VALUE_PREFIX", 'Enum value name "DTYPE_UNSPECIFIED" should be prefixed with "D_TYPE_".'): 1,
    ("ENUM_VALUE_PREFIX", 'Enum value name "DTYPE_FLOAT32" should be prefixed with "D_TYPE_".'): 1,
    ("RPC_REQUEST_RESPONSE_UNIQUE",
     '"insight.v1.StepRequest" is used as the request or response type for multiple RPCs.'): 2,
    ("RPC_REQUEST_RESPONSE_UNIQUE",
     '"insight.v1.StepReply" is used as the request or response type for multiple RPCs.'): 2,
    ("RPC_REQUEST_STANDARD_NAME",
     'RPC request type "StepRequest" should be named "ScoreStepRequest" or '
     '"HelpServiceScoreStepRequest".'): 1,
    ("RPC_REQUEST_STANDARD_NAME",
     'RPC request type "StepRequest" should be named "StreamStepsRequest" or '
     '"HelpServiceStreamStepsRequest".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "StepReply" should be named "ScoreStepResponse" or '
     '"HelpServiceScoreStepResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "StepReply" should be named "StreamStepsResponse" or '
     '"HelpServiceStreamStepsResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "StartEpisodeReply" should be named "StartEpisodeResponse" or '
     '"HelpServiceStartEpisodeResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "EpisodeSummary" should be named "EndEpisodeResponse" or '
     '"HelpServiceEndEpisodeResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "ModelInfo" should be named "GetModelInfoResponse" or '
     '"HelpServiceGetModelInfoResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "ReloadModelReply" should be named "ReloadModelResponse" or '
     '"AdminServiceReloadModelResponse".'): 1,
    ("RPC_RESPONSE_STANDARD_NAME",
     'RPC response type "LabelStepsReply" should be named "LabelStepsResponse" or '
     '"LabelServiceLabelStepsResponse".'): 1,
})


def _buf(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([BUF, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def _config() -> dict:
    return yaml.safe_load((PROTO / "buf.yaml").read_text())


def test_lint_passes():
    res = _buf("lint", "proto", "--error-format=text")
    assert res.returncode == 0, f"buf lint proto:\n{res.stdout}{res.stderr}"


def test_lint_exceptions_silence_only_the_released_names():
    config = _config()
    ignored = config["lint"].pop("ignore_only")
    assert config["lint"]["use"] == ["STANDARD"]
    # Every exception is scoped to the released file, not to the whole module.
    assert all(paths == [HELP] for paths in ignored.values()), ignored
    # Lint with the same rules but no exceptions: exactly the frozen findings, nothing new.
    res = _buf("lint", "--error-format=json", "--config", json.dumps(config), cwd=PROTO)
    assert res.returncode in (0, 100), res.stderr
    findings = [json.loads(line) for line in res.stdout.splitlines() if line.strip()]
    assert all(f["path"] == HELP for f in findings), findings
    got = Counter((f["type"], f["message"]) for f in findings)
    new = got - KNOWN_FINDINGS
    assert not new, f"new lint findings (name the new element per buf's STANDARD rules): {dict(new)}"
    assert got == KNOWN_FINDINGS, f"exceptions no longer needed: {dict(KNOWN_FINDINGS - got)}"
    # And no exception is listed that nothing needs.
    assert set(ignored) == {rule for rule, _ in KNOWN_FINDINGS}


def _released(commit: str, dest: Path) -> Path:
    """The released help.proto extracted into a module folder, or skip without that history."""
    if shutil.which("git") is None:
        pytest.skip("git not installed: cannot extract the released proto")
    probe = subprocess.run(["git", "cat-file", "-e", f"{commit}:proto/{HELP}"], cwd=ROOT,
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"git history without {commit} (shallow clone or not a checkout): "
                    f"cannot compare against the released proto; {probe.stderr.strip()}")
    text = subprocess.run(["git", "show", f"{commit}:proto/{HELP}"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    (dest / HELP).parent.mkdir(parents=True)
    (dest / HELP).write_text(text)
    return dest


def test_breaking_category_is_wire_json():
    assert _config()["breaking"]["use"] == ["WIRE_JSON"]


@pytest.mark.parametrize("commit", list(RELEASES.values()), ids=list(RELEASES))
def test_no_wire_break_against_release(commit, tmp_path):
    against = _released(commit, tmp_path / "released")
    res = _buf("breaking", "proto", "--against", str(against), "--error-format=text")
    assert res.returncode == 0, f"wire break against {commit}:\n{res.stdout}{res.stderr}"


def test_breaking_check_catches_a_json_rename(tmp_path):
    """The check bites: renaming a field keeps the binary wire but changes its JSON name."""
    changed = tmp_path / "changed"
    shutil.copytree(PROTO, changed, ignore=shutil.ignore_patterns("*.py", "*.md", "__pycache__"))
    proto = changed / HELP
    text = proto.read_text()
    assert "  string task = 4;\n" in text
    proto.write_text(text.replace("  string task = 4;\n", "  string task_text = 4;\n", 1))
    res = _buf("breaking", str(changed), "--against", "proto", "--error-format=text")
    assert res.returncode != 0, res.stdout + res.stderr
    assert "task" in res.stdout and "json" in res.stdout.lower(), res.stdout
