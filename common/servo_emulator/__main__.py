"""The process of an ArmProcess: serves its arm and carries out its parent's calls, over
the pipe whose file descriptor follows --control-fd. Run as `python -m
teledemo.common.servo_emulator` (a module the package does not import, so that running it
re-imports nothing)."""

import sys
from multiprocessing.connection import Connection

from teledemo.common.servo_emulator.process import serve_arm

serve_arm(Connection(int(sys.argv[sys.argv.index("--control-fd") + 1])))
