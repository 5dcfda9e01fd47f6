"""Test-wide settings: batch commands run in-process unless a test asks for workers
(tests/test_executors.py), so that the suite does not start a pool per command."""

import os

os.environ.setdefault("REACHAUDIT_EXECUTOR", "serial")
