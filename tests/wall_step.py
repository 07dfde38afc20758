"""Run a teledemo process whose wall clock steps back by STEP_S once the file named by
$WALL_STEP_FILE exists: what an NTP correction does to a running process."""

from __future__ import annotations

import os
import runpy
import sys
import time

STEP_S = 60.0

_wall_ns = time.time_ns
_flag = os.environ["WALL_STEP_FILE"]


def _stepped_ns() -> int:
    return _wall_ns() - (int(STEP_S * 1e9) if os.path.exists(_flag) else 0)


time.time_ns = _stepped_ns
time.time = lambda: _stepped_ns() / 1e9

if __name__ == "__main__":
    module = sys.argv.pop(1)
    runpy.run_module(module, run_name="__main__", alter_sys=True)
