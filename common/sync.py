"""The sync report: how complete and how well aligned an episode's streams are.

Computed from each message's capture stamp (stamp_ns) and seq, and the control loop's
lateness each robot state carries, so the logger, `teledemo recover` and `inspect` give the
same figures for the same file.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from teledemo.common.clock import ClockTrack


@dataclasses.dataclass
class SyncThresholds:
    """When a stream needs a look: launch.yaml's `sync:` section. The logger flags an
    episode for review with these, and the monitor warns live with the same figures, so
    the live view and the episode's flag agree. A camera is judged against the robot
    state."""

    max_interval_s: float = 0.25
    """Longest allowed time between two frames (or states) of one stream."""
    max_dropped_ratio: float = 0.01
    """Messages missing from seq gaps, as a share of those received."""
    max_skew_p99_ms: float = 20.0
    """p99 of each camera frame's distance to the nearest robot state sample."""
    min_rate_ratio: float = 0.9
    """Effective rate against the stream's expected rate, where one is known."""
    max_latency_ms: float = 1000.0
    """Time from a message's stamp to its receipt (the episode: its p99; the monitor: its
    recent average): past this the stream stalled on its way (a cut network), even if
    nothing was lost. Two sim cameras rendering on two loaded cores reach p99s of
    200-300 ms without any fault, so a lower bound would flag healthy streams."""
    max_clock_offset_ms: float = 2.0
    """How far a machine's clock may be from the launcher's machine's, and how far it may
    drift during an episode, as its agent measured it: past this, frames and states
    stamped on two machines are misaligned by as much (teledemo measures clocks; chrony
    or PTP sets them)."""


MAX_GAPS_LISTED = 20


def _gaps(times: np.ndarray, gap_s: float, t0: int) -> list[list[float]]:
    """Every interval of sorted `times` longer than gap_s, as [start, length] in seconds
    after t0."""
    intervals = np.diff(times)
    where = np.flatnonzero(intervals > gap_s * 1e9)[:MAX_GAPS_LISTED]
    return [
        [round(float(times[i] - t0) / 1e9, 3), round(float(intervals[i]) / 1e9, 3)] for i in where
    ]


def seq_drops(seqs: list[int]) -> int:
    """Messages missing from seq gaps, in arrival order. A publisher that restarts counts
    from 1 again: each of its runs is judged on its own, so one run's seqs cannot fill
    another's holes."""
    arr = np.asarray(seqs, dtype=np.int64)
    if len(arr) < 2:
        return 0
    steps = np.diff(arr)
    return int(np.sum(steps[steps > 1] - 1))


def skipped_frames(frame_indexes: list[int], seqs: list[int]) -> int:
    """Frames a camera counted but never sent, from its frame_index per message in arrival
    order: a jump in the index between two messages that are consecutive on the bus (a
    jump in seq too is a transport drop, counted as such; an index going back is a
    restarted camera)."""
    skipped = 0
    pairs = zip(frame_indexes, frame_indexes[1:], seqs, seqs[1:], strict=False)
    for i0, i1, s0, s1 in pairs:
        if s1 == s0 + 1 and i1 > i0 + 1:
            skipped += i1 - i0 - 1
    return skipped


def stream_report(
    stamps_ns: list[int],
    seqs: list[int],
    recv_ns: list[int] | None = None,
    expected_hz: float | None = None,
    gap_s: float = 0.25,
    t0_ns: int | None = None,
) -> dict:
    """Frames, effective rate, seq-gap drops and the longest interval of one stream.

    `gaps`: every stamp interval longer than gap_s, as [start, length] in seconds after
    t0_ns (default: the first stamp): data missing, e.g. a restarted camera. `stalls`: the
    same for receive times, with the stamp-to-receive latency: data late, e.g. a cut
    network whose frames TCP delivered once the link was back."""
    stamps = np.sort(np.asarray(stamps_ns, dtype=np.int64))
    span_s = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else 0.0
    dropped = seq_drops(seqs)
    report: dict[str, float | int] = {
        "frames": len(stamps),
        "rate_hz": round((len(stamps) - 1) / span_s, 3) if span_s > 0 else 0.0,
        "dropped": dropped,
        "max_interval_s": round(float(np.max(np.diff(stamps))) / 1e9, 6) if span_s else 0.0,
    }
    t0 = int(stamps[0]) if t0_ns is None and len(stamps) else t0_ns or 0
    if len(stamps) > 1:
        report["gaps"] = _gaps(stamps, gap_s, t0)
    if recv_ns is not None and len(recv_ns) == len(stamps_ns) and len(stamps):
        recv = np.asarray(recv_ns, dtype=np.int64)
        latency = (recv - np.asarray(stamps_ns, dtype=np.int64)) / 1e6
        report["latency_p50_ms"] = round(float(np.percentile(latency, 50)), 3)
        report["latency_p99_ms"] = round(float(np.percentile(latency, 99)), 3)
        report["latency_max_ms"] = round(float(np.max(latency)), 3)
        report["stalls"] = _gaps(np.sort(recv), gap_s, t0)
    if expected_hz:
        report["expected_hz"] = expected_hz
    return report


def nearest(stamps: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each tick, the index of the nearest of the sorted stamps and its distance."""
    right = np.clip(np.searchsorted(stamps, ticks), 0, len(stamps) - 1)
    left = np.clip(right - 1, 0, len(stamps) - 1)
    d_left, d_right = np.abs(ticks - stamps[left]), np.abs(stamps[right] - ticks)
    pick = np.where(d_left <= d_right, left, right)
    return pick, np.minimum(d_left, d_right)


def skew_report(frame_stamps_ns: list[int], state_stamps_ns: list[int]) -> dict[str, float]:
    """|stamp_ns| distance of each frame to the nearest state sample, in milliseconds.

    Frames captured outside the recorded state timeline (a camera's first frame can show
    a state from just before the start) are counted, not judged: a state stream that
    stops early shows as its own longest interval."""
    states = np.sort(np.asarray(state_stamps_ns, dtype=np.int64))
    frames = np.asarray(frame_stamps_ns, dtype=np.int64)
    if not len(states) or not len(frames):
        return {}
    inside = (frames >= states[0]) & (frames <= states[-1])
    outside = int(np.sum(~inside))
    frames = frames[inside]
    if not len(frames):
        return {"outside_state_span": outside}
    skew = nearest(states, frames)[1] / 1e6
    return {
        "skew_mean_ms": round(float(np.mean(skew)), 3),
        "skew_p99_ms": round(float(np.percentile(skew, 99)), 3),
        "skew_max_ms": round(float(np.max(skew)), 3),
        "outside_state_span": outside,
    }


def loop_report(lateness_ms: list[float], missed_deadlines: list[int]) -> dict[str, float | int]:
    """The control loop's timing over an episode, from what each robot state carries: how
    late the ticks began (p50, p99, max) and how many missed their deadline. The driver's
    missed-deadline count is cumulative; a driver that restarts counts from 0 again, so
    only increases add up."""
    if not lateness_ms:
        return {}
    late = np.asarray(lateness_ms, dtype=float)
    steps = np.diff(np.asarray(missed_deadlines, dtype=np.int64))
    return {
        "lateness_p50_ms": round(float(np.percentile(late, 50)), 3),
        "lateness_p99_ms": round(float(np.percentile(late, 99)), 3),
        "lateness_max_ms": round(float(np.max(late)), 3),
        "missed_deadlines": int(np.sum(steps[steps > 0])),
    }


def sync_report(
    streams: dict[str, tuple[list[int], list[int], list[int]]],
    cameras: list[str],
    state_topic: str,
    thresholds: SyncThresholds,
    expected_hz: dict[str, float] | None = None,
    machines: dict[str, str] | None = None,
    clocks: dict[str, ClockTrack] | None = None,
    loop: tuple[list[float], list[int]] | None = None,
    frame_indexes: dict[str, list[int]] | None = None,
) -> tuple[dict[str, dict], list[str]]:
    """The per-stream report (cameras and the state stream) and the reasons to flag it.

    streams maps a topic to its (stamps_ns, seqs, recv_ns); machines a topic to the
    machine that stamped it (none: the launcher's); clocks a machine to its recorded
    offsets, with which each camera's skew is also given on the launcher's clock
    (`corrected_skew_*`); `loop`, the lateness (ms) and missed-deadline count each robot
    state carried, adds the control loop's timing to the state stream's entry;
    `frame_indexes`, each camera's frame_index per frame, its `skipped` frames (gaps in its
    own count: a sim camera that fell behind and rendered the newest state)."""
    expected_hz = expected_hz or {}
    machines, clocks = machines or {}, clocks or {}

    def on_reference(topic: str) -> list[int]:
        track = clocks.get(machines.get(topic, ""))
        stamps = streams[topic][0]
        return track.to_reference(stamps).tolist() if track else stamps

    report: dict[str, dict] = {}
    flags: list[str] = []
    state = streams.get(state_topic)
    t0_ns = min((min(st) for st, *_ in streams.values() if st), default=None)
    for topic in [*cameras, state_topic]:
        if topic not in streams or not streams[topic][0]:
            if topic == state_topic and cameras:
                flags.append(f"{topic}: no robot state recorded")
            continue
        stamps, seqs, recv = streams[topic]
        entry: dict = stream_report(
            stamps, seqs, recv, expected_hz.get(topic), thresholds.max_interval_s, t0_ns
        )
        if machines.get(topic):
            entry["machine"] = machines[topic]
        if topic in cameras and state:
            entry.update(skew_report(stamps, state[0]))
            if clocks:
                corrected = skew_report(on_reference(topic), on_reference(state_topic))
                entry.update({f"corrected_{k}": v for k, v in corrected.items()})
        if topic == state_topic and loop and loop[0]:
            entry["loop"] = loop_report(*loop)
        if frame_indexes and frame_indexes.get(topic):
            entry["skipped"] = skipped_frames(frame_indexes[topic], seqs)
        report[topic] = entry
        flags += _judge(topic, entry, thresholds)
    return report, flags


def _judge(topic: str, entry: dict, t: SyncThresholds) -> list[str]:
    reasons = []
    if entry["max_interval_s"] > t.max_interval_s:
        reasons.append(
            f"{topic}: longest interval {entry['max_interval_s']:.3f} s > {t.max_interval_s} s"
        )
    if entry["frames"] and entry["dropped"] / entry["frames"] > t.max_dropped_ratio:
        reasons.append(f"{topic}: {entry['dropped']} dropped of {entry['frames']} received")
    skipped = entry.get("skipped", 0)
    if entry["frames"] and skipped / entry["frames"] > t.max_dropped_ratio:
        reasons.append(
            f"{topic}: {skipped} frames skipped by the camera, which fell behind "
            f"(of {entry['frames'] + skipped})"
        )
    if entry.get("skew_p99_ms", 0.0) > t.max_skew_p99_ms:
        reasons.append(f"{topic}: skew p99 {entry['skew_p99_ms']:.1f} ms > {t.max_skew_p99_ms} ms")
    if entry.get("latency_p99_ms", 0.0) > t.max_latency_ms:
        longest = max((length for _, length in entry.get("stalls", [])), default=0.0)
        reasons.append(
            f"{topic}: arrived late, p99 {entry['latency_p99_ms']:.0f} ms > "
            f"{t.max_latency_ms:g} ms (max {entry['latency_max_ms']:.0f} ms; longest stall "
            f"{longest:.1f} s)"
        )
    expected = entry.get("expected_hz")
    if expected and entry["rate_hz"] < t.min_rate_ratio * expected:
        reasons.append(f"{topic}: rate {entry['rate_hz']:.1f} Hz < {t.min_rate_ratio} x {expected}")
    return reasons
