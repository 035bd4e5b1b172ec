"""Suite-wide settings.

Sidecars started by tests (`insight serve` subprocesses and `load_config`) serve the eager model
unless a test asks for another runtime: most tests make a fresh checkpoint, and compiling each one
(AOTInductor, about 45 s on two cores) would dominate the suite. The compiled runtime has its own
tests (tests/core/test_runtime.py) and the README tour serves the shipped model with the default
runtime (`auto`).
"""

import os

os.environ.setdefault("INSIGHT_RUNTIME", "eager")
