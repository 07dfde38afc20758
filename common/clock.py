"""One clock across machines: how far a machine's clock is from the launcher's machine's,
measured NTP-style, and stamps put on the launcher's clock with it.

One exchange has four stamps: t1 the client sends, t2 the server receives, t3 it replies,
t4 the client receives (t1 and t4 by the client's clock, t2 and t3 by the server's). If
both legs take as long, the client's clock is ahead by ((t1 - t2) + (t4 - t3)) / 2 (NTP's
offset with the opposite sign); however the legs differ, the true offset is within half
the round trip (t4 - t1) - (t3 - t2) of that. Of a burst, the exchange with the shortest
round trip waited least in queues: its offset is taken, with half its round trip as the
uncertainty. teledemo measures the offset; it never sets a clock.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np


@dataclasses.dataclass(frozen=True)
class Exchange:
    """One request and its reply, with the four stamps."""

    sent_ns: int
    """t1, client clock."""
    received_ns: int
    """t2, server clock."""
    replied_ns: int
    """t3, server clock."""
    returned_ns: int
    """t4, client clock."""

    @property
    def rtt_ns(self) -> int:
        """Time on the wire both ways: the round trip less the server's own time."""
        return (self.returned_ns - self.sent_ns) - (self.replied_ns - self.received_ns)

    @property
    def offset_ns(self) -> int:
        """The client's clock minus the server's, if both legs took as long."""
        return ((self.sent_ns - self.received_ns) + (self.returned_ns - self.replied_ns)) // 2


@dataclasses.dataclass(frozen=True)
class Estimate:
    """The offset a burst of exchanges gives."""

    offset_ns: int
    uncertainty_ns: int
    rtt_ns: int
    sample_time_ns: int
    """When the exchange used was answered, on the server's clock."""
    samples: int
    """Exchanges of the burst that could be used."""


def estimate(exchanges: Iterable[Exchange]) -> Estimate | None:
    """The offset of the burst's shortest round trip; None if no exchange is usable. A
    negative round trip (a clock stepped during the exchange) is not."""
    usable = [e for e in exchanges if e.rtt_ns >= 0]
    if not usable:
        return None
    best = min(usable, key=lambda e: e.rtt_ns)
    return Estimate(
        offset_ns=best.offset_ns,
        uncertainty_ns=(best.rtt_ns + 1) // 2,
        rtt_ns=best.rtt_ns,
        sample_time_ns=(best.received_ns + best.replied_ns) // 2,
        samples=len(usable),
    )


@dataclasses.dataclass
class ClockTrack:
    """One machine's offsets over an episode, as they were recorded, to put that
    machine's stamps on the reference clock."""

    reference: str = ""
    """The machine the offsets are measured against (the launcher's)."""
    times_ns: list[int] = dataclasses.field(default_factory=list)
    """When each offset was measured, on the reference clock."""
    offsets_ns: list[int] = dataclasses.field(default_factory=list)
    uncertainties_ns: list[int] = dataclasses.field(default_factory=list)

    def add(self, time_ns: int, offset_ns: int, uncertainty_ns: int) -> None:
        self.times_ns.append(int(time_ns))
        self.offsets_ns.append(int(offset_ns))
        self.uncertainties_ns.append(int(uncertainty_ns))

    def offsets_at(self, stamps_ns: Iterable[int]) -> np.ndarray:
        """The offset in force at each stamp of this machine's clock: interpolated between
        measurements, the first or last one outside them."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if not self.times_ns:
            return np.zeros(len(stamps), dtype=np.int64)
        offsets = np.asarray(self.offsets_ns, dtype=np.int64)
        local = np.asarray(self.times_ns, dtype=np.int64) + offsets  # on this machine's clock
        order = np.argsort(local, kind="stable")
        base = int(local[order[0]])  # float64 keeps ns only near zero
        at = np.interp(stamps - base, local[order] - base, offsets[order])
        return np.round(at).astype(np.int64)

    def to_reference(self, stamps_ns: Iterable[int]) -> np.ndarray:
        """This machine's stamps on the reference clock."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        return stamps - self.offsets_at(stamps)


def clock_report(tracks: dict[str, ClockTrack], max_offset_ms: float) -> tuple[dict, list[str]]:
    """Per machine: its offset over the episode (median, range, uncertainty), its drift
    (last minus first measurement); and the reasons to flag the episode: an offset or a
    drift past max_offset_ms."""
    report: dict[str, dict] = {}
    flags: list[str] = []
    for machine, track in sorted(tracks.items()):
        if not track.offsets_ns:
            continue
        order = np.argsort(track.times_ns, kind="stable")
        offsets = np.asarray(track.offsets_ns, dtype=np.int64)[order] / 1e6
        entry = {
            "reference": track.reference,
            "samples": len(offsets),
            "offset_ms": round(float(np.median(offsets)), 3),
            "offset_min_ms": round(float(offsets.min()), 3),
            "offset_max_ms": round(float(offsets.max()), 3),
            "uncertainty_ms": round(float(np.median(track.uncertainties_ns)) / 1e6, 3),
            "drift_ms": round(float(offsets[-1] - offsets[0]), 3),
        }
        report[machine] = entry
        against = f"{track.reference}'s" if track.reference else "the reference"
        if abs(entry["offset_ms"]) > max_offset_ms:
            flags.append(
                f"clock of {machine}: {entry['offset_ms']:+.1f} ms from {against} "
                f"(±{entry['uncertainty_ms']:.2f} ms) > {max_offset_ms:g} ms"
            )
        if abs(entry["drift_ms"]) > max_offset_ms:
            flags.append(
                f"clock of {machine}: drifted {entry['drift_ms']:+.1f} ms over the episode "
                f"> {max_offset_ms:g} ms"
            )
    return report, flags


def tracks_from_recorded(bodies: Iterable[dict]) -> dict[str, ClockTrack]:
    """Each machine's track from recorded ClockOffset messages (their JSON bodies)."""
    tracks: dict[str, ClockTrack] = {}
    for body in bodies:
        track = tracks.setdefault(body["machine"], ClockTrack(body.get("reference", "")))
        track.add(body["sample_time_ns"], body["offset_ns"], body["uncertainty_ns"])
    return tracks
