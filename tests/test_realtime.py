"""Real-time scheduling from launch.yaml's `realtime:`, on real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import zenoh
from mcap.reader import make_reader

from teledemo.common import realtime
from teledemo.common.bus import Bus, PubMaster, SubMaster
from teledemo.common.config import ConfigError, load_launch
from teledemo.schemas import (
    CameraFrame,
    EStop,
    Heartbeat,
    InputState,
    RobotCommand,
    RobotState,
    RobotStatus,
    topics,
)

from .conftest import process_cmd, zenoh_override
from .harness import wait_for_message
from .test_logger import ask, start_logger, stop_logger, wait_status

ROOT = os.geteuid() == 0


def heartbeat_of(zenoh_section, prefix: str, process: str, cmd: list[str]):
    """Start `cmd` and wait for its first heartbeat: (the heartbeat, the process)."""
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    bus = Bus("realtime-test", prefix, zenoh_section)
    sm = SubMaster(bus, [topics.heartbeat_topic(process)])
    try:
        deadline = time.monotonic() + 60
        while not isinstance(beat := sm[topics.heartbeat_topic(process)], Heartbeat):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, f"no heartbeat from {process}"
            sm.update(timeout=0.1)
        return beat, proc
    finally:
        bus.close()


def stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    _, err = proc.communicate(timeout=30)
    return err


@pytest.mark.slow
@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_a_realtime_process_and_every_zenoh_thread_run_sched_fifo(zenoh_loopback, prefix):
    """launch.yaml gives the mapper SCHED_FIFO 55: applied before its Zenoh session opens,
    so every thread of the process, Zenoh's runtime threads included, has it."""
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    beat, proc = heartbeat_of(zenoh_loopback, prefix, "mapper", process_cmd("mapper", *args))
    try:
        assert beat.realtime and beat.scheduling.startswith("SCHED_FIFO 55"), beat
        assert beat.scheduling_refused == ""
        threads = sorted(Path(f"/proc/{proc.pid}/task").iterdir())
        names = {t.name: (t / "comm").read_text().strip() for t in threads}
        assert len(threads) > 3  # Zenoh's runtime threads
        assert any(n != "python" for n in names.values()), names  # named Zenoh threads
        for t in threads:
            tid = int(t.name)
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO, names[t.name]
            assert os.sched_getparam(tid).sched_priority == 55, names[t.name]
    finally:
        err = stop(proc)
    assert "scheduling: SCHED_FIFO 55" in err


@pytest.mark.slow
def test_a_refused_priority_runs_normally_and_says_how_to_allow_it(zenoh_loopback, prefix):
    """As an unprivileged user (setpriv; or already one) the mapper still runs, with normal
    scheduling, says once what was refused and how to allow it, and its heartbeat says so."""
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    cmd = process_cmd("mapper", *args)
    if ROOT:
        cmd = [
            "setpriv",
            "--reuid=nobody",
            "--regid=nogroup",
            "--clear-groups",
            "--inh-caps=-all",
            *cmd,
        ]
    beat, proc = heartbeat_of(zenoh_loopback, prefix, "mapper", cmd)
    try:
        assert not beat.realtime and beat.scheduling.startswith("normal"), beat
        assert "SCHED_FIFO priority 55 refused" in beat.scheduling_refused
        assert "setcap cap_sys_nice+ep" in beat.scheduling_refused
        assert "rtprio" in beat.scheduling_refused
    finally:
        err = stop(proc)
    assert err.count("SCHED_FIFO priority 55 refused") == 1


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("{priority: 100}", "processes[0].realtime: priority must be 0 (off) to 99, not 100"),
        ("{nice: 30}", "processes[0].realtime: nice must be -20 to 19, not 30"),
        ("{priority: 50, nice: 5}", "nice applies to normal scheduling only"),
        ("{prio: 5}", "processes[0].realtime.prio: unknown key"),
    ],
)
def test_a_bad_realtime_section_names_the_key(tmp_path, value, message):
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"processes:\n  - name: mapper\n    realtime: {value}\n")
    with pytest.raises(ConfigError) as err:
        load_launch(rig, [])
    assert message in str(err.value) and str(rig) in str(err.value)


def wait_for(sm: SubMaster, topic: str, what: str, ok, timeout: float = 30.0):
    """The first message on `topic` (from now) for which ok(msg) holds."""
    return wait_for_message(sm, f"{what} on {topic}", ok, timeout, topic)


@pytest.mark.slow
def test_missed_deadlines_reach_the_heartbeat_and_the_sync_report(tmp_path, zenoh_loopback, prefix):
    """The sim driver is stopped (SIGSTOP) for 0.4 s mid-episode: the ticks after it begin
    late. Its heartbeat counts the missed deadlines, each robot state carries its tick's
    lateness, and the episode's sync report gives the control loop's lateness and misses."""
    logger, bus, pm, status = start_logger(tmp_path, zenoh_loopback, prefix)
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    robot = subprocess.Popen(process_cmd("sim_robot", *args), stderr=subprocess.DEVNULL)
    beat, state = topics.heartbeat_topic("sim_robot"), topics.ROBOT_STATE
    sm = SubMaster(bus, [beat, state], queued=[beat, state])
    try:
        wait_for(sm, state, "robot state", lambda m: isinstance(m, RobotState), timeout=60)
        started = time.time_ns()
        assert ask(pm, "start", task="stall").result == "ok"
        wait_status(status, "recording")
        wait_for(sm, state, "a recorded state", lambda m: m.stamp_ns > started + 3e8)
        before = wait_for(sm, beat, "a heartbeat", lambda m: isinstance(m, Heartbeat))
        robot.send_signal(signal.SIGSTOP)
        time.sleep(0.4)  # the stall itself
        robot.send_signal(signal.SIGCONT)
        late = wait_for(sm, state, "a late tick", lambda m: m.loop_lateness_ms >= 300)
        assert late.loop_missed_deadlines > 0
        after = wait_for(
            sm,
            beat,
            "a heartbeat with the misses",
            lambda m: m.missed_deadlines > before.missed_deadlines,
        )
        assert after.lateness_max_ms >= 300
        wait_for(sm, state, "states after the stall", lambda m: m.stamp_ns > late.stamp_ns + 3e8)
        assert ask(pm, "stop").result == "ok"
        wait_status(status, "idle", timeout=30)
    finally:
        robot.terminate()
        robot.wait(timeout=30)
        stop_logger(logger, bus, tmp_path)
    [episode] = sorted(tmp_path.glob("episode_*.mcap"))
    with open(episode, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]
        states = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/robot/state"])]
    loop = json.loads(meta["sync"])["robot/state"]["loop"]
    # The report gives it to the µs (common/sync.py rounds to 3 places).
    assert loop["lateness_max_ms"] == pytest.approx(
        max(s["loop_lateness_ms"] for s in states), abs=5e-4
    )
    assert loop["lateness_max_ms"] >= 300
    assert loop["missed_deadlines"] >= 1
    assert (
        loop["missed_deadlines"]
        == states[-1]["loop_missed_deadlines"] - states[0]["loop_missed_deadlines"]
    )
    assert loop["lateness_p50_ms"] < 0.5 * 1000 / 30  # the other ticks were on time


def test_the_control_path_goes_at_real_time_priority_and_frames_at_data(zenoh_loopback, prefix):
    """What another session receives: commands, the e-stop, robot state and input at
    Zenoh's REAL_TIME priority; camera frames and everything else at DATA."""
    sender, receiver = (
        Bus("sender", prefix, zenoh_loopback),
        Bus("receiver", prefix, zenoh_loopback),
    )
    got: dict[str, zenoh.Priority] = {}
    sub = receiver.session.declare_subscriber(
        receiver.key("**"), lambda s: got.setdefault(receiver.topic(str(s.key_expr)), s.priority)
    )
    try:
        pm = PubMaster(sender)
        pm.declare(topics.camera_topic("front"), bulk=True)
        sent = {
            topics.ROBOT_COMMAND: RobotCommand(mode="ee_velocity"),
            topics.ROBOT_ESTOP: EStop(engaged=True),
            topics.input_topic("gamepad"): InputState(device="gamepad"),
            topics.camera_topic("front"): CameraFrame(
                camera="front", width=1, height=1, jpeg=b"x", intrinsics=np.ones(4)
            ),
            topics.ROBOT_STATUS: RobotStatus(robot_type="arm"),
        }
        deadline = time.monotonic() + 20
        while set(got) != set(sent):
            assert time.monotonic() < deadline, f"received only {sorted(got)}"
            for topic, msg in sent.items():
                pm.send(topic, msg)
            time.sleep(0.05)
    finally:
        sub.undeclare()
        sender.close()
        receiver.close()
    real_time = {topics.ROBOT_COMMAND, topics.ROBOT_ESTOP, topics.input_topic("gamepad")}
    for topic, priority in got.items():
        want = zenoh.Priority.REAL_TIME if topic in real_time else zenoh.Priority.DATA
        assert priority == want, (topic, priority)


def spinning(setup: str) -> str:
    """Code for a process that runs `setup`, says so, then spins for ever."""
    return f'{setup}\nprint("spinning", flush=True)\nwhile True:\n    pass\n'


SPINNER = spinning(
    "from teledemo.common.realtime import RealtimeConfig, apply\n"
    "assert apply(RealtimeConfig(priority=70, cpus=[0])).realtime"
)
RIVAL = spinning("import os\nos.sched_setaffinity(0, [0])")


@pytest.mark.slow
@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root or CAP_SYS_NICE here")
def test_a_spinning_realtime_process_does_not_stop_the_logger(tmp_path, zenoh_loopback, prefix):
    """A process stuck in a loop at SCHED_FIFO 70 on CPU 0, above the whole rig: the
    kernel leaves 5% of that CPU to normal tasks that want it, the sim driver (SCHED_FIFO
    60) and the logger move to the other, and a whole episode is recorded and saved while
    it spins, with no gap in the robot state."""
    logger, bus, pm, status = start_logger(tmp_path, zenoh_loopback, prefix)
    args = ["--set", f"rig.prefix={prefix}", "--set", zenoh_override(zenoh_loopback)]
    robot = subprocess.Popen(process_cmd("sim_robot", *args), stderr=subprocess.DEVNULL)
    sm = SubMaster(bus, [topics.ROBOT_STATE], queued=[topics.ROBOT_STATE])
    spinner = rival = None
    try:
        wait_for(sm, topics.ROBOT_STATE, "robot state", lambda m: True, timeout=60)
        spinner = subprocess.Popen(
            [sys.executable, "-c", SPINNER], stdout=subprocess.PIPE, text=True
        )
        assert spinner.stdout.readline().strip() == "spinning"
        assert os.sched_getscheduler(spinner.pid) == os.SCHED_FIFO
        started = time.time_ns()
        assert ask(pm, "start", task="spin").result == "ok"
        wait_status(status, "recording")
        wait_for(sm, topics.ROBOT_STATE, "2 s of states", lambda m: m.stamp_ns > started + 2e9)
        assert ask(pm, "stop").result == "ok"
        wait_status(status, "saved", timeout=30)
        assert spinner.poll() is None  # it spun all through the episode
        # A normal task that wants the spinner's CPU: the kernel leaves it 5% of it (RT
        # throttling, or on newer kernels the fair server, which gives that share only
        # while a normal task is waiting there; with none, the spinner has all of it).
        rival = subprocess.Popen([sys.executable, "-c", RIVAL], stdout=subprocess.PIPE, text=True)
        assert rival.stdout.readline().strip() == "spinning"
        spin, other = psutil.Process(spinner.pid), psutil.Process(rival.pid)
        before, rival_before, t0 = spin.cpu_times(), other.cpu_times(), time.monotonic()
        time.sleep(2.0)  # the shares of CPU 0 over two RT periods
        after, rival_after, t1 = spin.cpu_times(), other.cpu_times(), time.monotonic()
    finally:
        for proc in (spinner, rival):
            if proc is not None:
                proc.kill()
                proc.wait()
        robot.terminate()
        robot.wait(timeout=30)
        stop_logger(logger, bus, tmp_path)

    def share(a, b) -> float:
        return (b.user + b.system - a.user - a.system) / (t1 - t0)

    spun, waited = share(before, after), share(rival_before, rival_after)
    assert 0.5 < spun < 0.98, spun  # it took its CPU, less what the kernel kept back
    assert waited > 0.01, waited  # and a normal task on that CPU still ran
    [episode] = sorted(tmp_path.glob("episode_*.mcap"))
    with open(episode, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]
    state = json.loads(meta["sync"])["robot/state"]
    assert state["frames"] >= 50  # 30 Hz for about 2 s
    assert state["max_interval_s"] < 0.25, state


@pytest.mark.parametrize(
    ("cpus", "allowed", "want"),
    [
        ("control", [0, 1, 2, 3], [3]),
        ("others", [0, 1, 2, 3], [0, 1, 2]),
        ("control", [2, 5, 7], [7]),  # what the process may use (taskset), not 0..n-1
        ("control", [0, 1], []),  # two CPUs: a core of its own would starve the cameras
        ("others", [0, 1], []),
        ([1], [0, 1], [1]),
    ],
)
def test_the_control_core_is_the_last_one_with_three_cpus_or_more(cpus, allowed, want):
    assert realtime.resolve_cpus(cpus, allowed) == want


def test_one_thread_raised_leaves_the_rest_of_the_process_normal():
    """The web process's server thread: SCHED_FIFO for it alone (as root), or the
    refusal saying how to allow it."""
    import threading

    got: dict = {}

    def serve() -> None:
        got["refused"] = realtime.raise_this_thread(45)
        got["policy"] = os.sched_getscheduler(0)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # this test's own thread

    thread = threading.Thread(target=serve)
    thread.start()
    thread.join()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the main thread: untouched
    if ROOT:
        assert (got["refused"], got["policy"]) == ("", os.SCHED_FIFO)
    else:
        assert (
            got["policy"] == os.SCHED_OTHER and "SCHED_FIFO priority 45 refused" in got["refused"]
        )


@pytest.mark.parametrize(
    ("runtime", "period", "release", "refused"),
    [
        (950_000, 1_000_000, "6.1.0-18-amd64", ""),  # the throttle's default
        (-1, 1_000_000, "7.3.0", "RT throttling is off"),
        (1_000_000, 1_000_000, "6.1.0-18-amd64", "older than the fair server"),
        (1_000_000, 1_000_000, "6.12.0", ""),  # the fair server keeps 5% back
        (1_000_000, 1_000_000, "7.3.0-fc-v793", ""),
        (1_000_000, 1_000_000, "weird", "older than the fair server"),
    ],
)
def test_a_kernel_that_would_let_a_spinning_process_hold_a_cpu_is_refused(
    runtime, period, release, refused
):
    problem = realtime.guard_problem(runtime, period, release)
    assert (refused in problem) if refused else problem == ""
