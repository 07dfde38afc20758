"""Die with the supervisor: under `teledemo launch` or an agent, get SIGTERM when the
supervisor dies, even by SIGKILL, so no process outlives it (an orphaned logger would keep
recording). Set after exec, not in a pre-exec hook, which is unsafe in a threaded parent.

`python -m teledemo.common.deathsig CMD ARGS...` does it for a program that knows nothing
of us (an agent's allow-listed command), then execs it: the setting survives the exec.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def die_with_supervisor() -> None:
    """Ask for SIGTERM at the death of the supervisor named by TELEDEMO_SUPERVISOR_PID."""
    parent = os.environ.get("TELEDEMO_SUPERVISOR_PID")
    if not parent:
        return
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):  # it died before we asked
        raise SystemExit(1)


if __name__ == "__main__":
    die_with_supervisor()
    try:
        os.execvp(sys.argv[1], sys.argv[1:])
    except OSError as exc:
        sys.exit(f"cannot start {sys.argv[1]}: {exc.strerror}")
