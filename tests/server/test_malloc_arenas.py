"""`--malloc-arenas`: glibc's arena cap, checked in a fresh process by glibc's own account of its
arenas (`malloc_stats`, one "Arena N:" block per arena, written to stderr)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")

# Eight threads allocate at once (64 KiB: below the mmap threshold, so from an arena), all alive
# together (the barrier), so that without a cap glibc gives each a new arena.
PROBE = """
import ctypes, sys, threading
from insight_server.app import limit_malloc_arenas
print(limit_malloc_arenas(int(sys.argv[1])))
EXTRA
barrier = threading.Barrier(8)
def work():
    held = [bytearray(1 << 16) for _ in range(16)]
    barrier.wait()
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
sys.stdout.flush()
ctypes.CDLL(None).malloc_stats()
"""


# A Sidecar with the default settings (and its gRPC threads), made after the probe's own call left
# glibc's default in place: the cap the Sidecar sets is what holds the threads.
SIDECAR = """
from insight_server.app import Sidecar
from insight_server.config import ServeConfig
sidecar = Sidecar(ServeConfig(grpc_address="127.0.0.1:0", zenoh_endpoint="none", metrics_address="none",
                              runtime="eager"), sys.argv[2])
"""


def arenas_after_eight_threads(cap: int, extra: str = "", *args: str) -> tuple[str, int]:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    r = subprocess.run([sys.executable, "-c", PROBE.replace("EXTRA", extra), str(cap), *args],
                       capture_output=True, text=True, timeout=120, check=True, env=env)
    said = r.stdout.strip().splitlines()[0]
    return said, sum(line.startswith("Arena ") for line in r.stderr.splitlines())


def test_the_cap_holds_eight_threads_to_two_arenas_and_zero_leaves_glibcs_default():
    assert arenas_after_eight_threads(2) == ("True", 2)
    said, arenas = arenas_after_eight_threads(0)
    assert said == "False" and arenas >= 8  # the main arena and one per thread (8 per core at most)


def test_a_sidecar_with_the_default_settings_caps_its_process_at_two_arenas(checkpoint):
    assert arenas_after_eight_threads(0, SIDECAR, str(checkpoint)) == ("False", 2)
