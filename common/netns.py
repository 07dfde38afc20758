"""Two "machines" in one box: Linux network namespaces joined by a veth pair, for the
two-machine tests and `teledemo bench distributed`. Needs root and iproute2.

Each namespace gets `lo` up, one end of the veth pair (10.77.0.1 and .2/24) and a
multicast route on it, so Zenoh's default multicast scouting finds the other side and no
packet leaves the namespaces.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence


class NetnsError(RuntimeError):
    """The namespaces could not be made here (not root, no iproute2, no permission)."""


def _ip(*args: str) -> None:
    run = subprocess.run(["ip", *args], capture_output=True, text=True)
    if run.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {run.stderr.strip() or run.returncode}")


class NetnsPair:
    """Namespaces `<tag>a` and `<tag>b`; `link(False)` cuts the cable, `link(True)` mends it."""

    def __init__(self, tag: str) -> None:
        if os.geteuid() != 0:
            raise NetnsError("network namespaces need root")
        if not shutil.which("ip"):
            raise NetnsError("no `ip` command: apt-get install iproute2")
        self.names = (f"{tag}a", f"{tag}b")
        self.veths = (f"{tag}va", f"{tag}vb")
        self.addresses = ("10.77.0.1", "10.77.0.2")
        self._made: list[str] = []
        try:
            for ns in self.names:
                _ip("netns", "add", ns)
                self._made.append(ns)
            _ip("link", "add", self.veths[0], "type", "veth", "peer", "name", self.veths[1])
            for ns, veth, addr in zip(self.names, self.veths, self.addresses, strict=True):
                _ip("link", "set", veth, "netns", ns)
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", veth)
                _ip("-n", ns, "link", "set", veth, "up")
                _ip("-n", ns, "link", "set", "lo", "up")
                _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", veth)
        except NetnsError:
            self.close()
            raise

    def cmd(self, side: int, argv: Sequence[str]) -> list[str]:
        """argv run inside namespace 0 (a) or 1 (b)."""
        return ["ip", "netns", "exec", self.names[side], *argv]

    def link(self, up: bool) -> None:
        _ip("-n", self.names[1], "link", "set", self.veths[1], "up" if up else "down")
        if up:  # a link going down takes its routes with it: put the multicast one back
            for ns, veth in zip(self.names, self.veths, strict=True):
                subprocess.run(
                    ["ip", "-n", ns, "route", "replace", "224.0.0.0/4", "dev", veth],
                    capture_output=True,
                )

    def close(self) -> None:
        for ns in self._made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        if self._made:  # a veth end still here (setup failed before moving it) would leak
            subprocess.run(["ip", "link", "del", self.veths[0]], capture_output=True)
        self._made.clear()

    def __enter__(self) -> NetnsPair:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
