"""`teledemo monitor` on a real terminal: a detached tmux session (private socket) runs the
dashboard against a launched rig; we read the screen with `capture-pane` and press its
keys with `send-keys`."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from teledemo.common.bus import Bus, SubMaster, TopicStats
from teledemo.schemas import EpisodeStatus, topics

from .conftest import LAUNCH, REPO, free_port
from .harness import RigUnderTest, cli_argv, set_args

CAMERA_ROW = re.compile(r"^\s*camera/front\s+([\d.]+)\s+30\s", re.MULTILINE)


def small_rig(tmp_path: Path, scripted: bool) -> Path:
    """launch.yaml cut down for 2 cores: the sim, one 320x240 camera, the logger, the web
    process, and (scripted) the mapper and the scripted operator. No monitor: the one under test is
    the dashboard."""
    data = yaml.safe_load(LAUNCH.read_text())
    keep = {"logger", "sim_robot", "camera_front", "web"} | (
        {"mapper", "input"} if scripted else set()
    )
    data["processes"] = [p for p in data["processes"] if p["name"] in keep]
    for name in ("monitor", "camera_wrist", "mapper", "input"):
        if name not in keep:
            data.pop(name, None)
    data["web"] = {"port": free_port(), "qr": False}  # its token: web-tls/ beside this file
    cam = data["camera_front"]["cameras"][0]
    cam.update(width=320, height=240)
    if scripted:
        data["input"]["device"] = "scripted"
        data["input"]["scripted"]["wait_for"] = [
            topics.ROBOT_STATE,
            topics.EPISODE_STATUS,
            topics.camera_topic("front"),
        ]
    path = tmp_path / "launch.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Rig(RigUnderTest):
    """A launched rig plus the dashboard in tmux; everything it started, it stops."""

    def __init__(self, tmp_path: Path, zenoh_section: dict, prefix: str, scripted: bool):
        if not shutil.which("tmux"):
            pytest.fail("tmux is needed (apt-get install tmux)")
        self.tmp = tmp_path
        self.data = tmp_path / "data"
        self.config = small_rig(tmp_path, scripted)
        self.overrides = set_args({"rig.prefix": prefix, "zenoh": zenoh_section})
        self.socket = f"teledemo-test-{os.getpid()}-{time.monotonic_ns()}"
        self.stderr = tmp_path / "dashboard.stderr"
        self.env = {**os.environ, "LANG": "C.UTF-8", "LC_ALL": "C.UTF-8"}
        self.env.setdefault("MUJOCO_GL", "egl")
        launch = cli_argv("launch", str(self.config), "--data", str(self.data), *self.overrides)
        super().__init__(
            [launch],
            tmp_path / "launch.out",
            prefix,
            zenoh_section,
            name="dashboard-test",
            env=self.env,
            new_session=True,
        )
        cmd = cli_argv("monitor", "--config", str(self.config), *self.overrides)
        self.tmux(
            "new-session",
            "-d",
            "-s",
            "dash",
            "-x",
            "160",
            "-y",
            "50",
            "-c",
            str(REPO),
            f"exec {shlex.join(cmd)} 2>{shlex.quote(str(self.stderr))}",
        )

    def tmux(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["tmux", "-u", "-L", self.socket, *args],
            capture_output=True,
            text=True,
            env=self.env,
            check=check,
            timeout=10,
        )

    def screen(self) -> str:
        out = self.tmux("capture-pane", "-p", "-t", "dash", check=False)
        return out.stdout if out.returncode == 0 else ""

    def press(self, *keys: str) -> None:
        for key in keys:
            literal = len(key) == 1
            self.tmux("send-keys", "-t", "dash", *(["-l"] if literal else []), key)

    def wait_screen(self, what: str, ok, timeout: float = 40.0) -> str:
        """Poll the pane until ok(text) holds; fail with the last screen and stderr."""
        deadline = time.monotonic() + timeout
        text = ""
        while time.monotonic() < deadline:
            text = self.screen()
            if text and ok(text):
                return text
            assert self.proc.poll() is None, f"the rig stopped:\n{self.launch_output()}"
            time.sleep(0.3)
        raise AssertionError(f"the dashboard never showed {what}:\n{text}\n{self.errors()}")

    def session_alive(self) -> bool:
        return self.tmux("has-session", "-t", "dash", check=False).returncode == 0

    def errors(self) -> str:
        err = self.stderr.read_text()[-3000:] if self.stderr.exists() else ""
        return f"--- dashboard stderr:\n{err}\n--- launch:\n{self.launch_output()}"

    def launch_output(self) -> str:
        return self.tail(3000)

    def close(self) -> str:
        self.tmux("kill-server", check=False)
        return super().close(signal.SIGINT)  # the supervisor stops them in order


@pytest.fixture
def rig_factory(tmp_path, zenoh_loopback, prefix):
    rigs: list[Rig] = []

    def make(scripted: bool) -> Rig:
        rigs.append(Rig(tmp_path, zenoh_loopback, prefix, scripted))
        return rigs[-1]

    yield make
    for rig in rigs:
        rig.close()


WEB_URL = re.compile(r"web console: https://127\.0\.0\.1:\d+/\?token=(\S+)")


def camera_rate(text: str) -> float | None:
    m = CAMERA_ROW.search(text)
    return float(m.group(1)) if m else None


@pytest.mark.slow
def test_dashboard_shows_rates_processes_and_recording(rig_factory):
    rig = rig_factory(scripted=True)

    def all_alive(text: str) -> bool:
        """Processes with their machine, state and heartbeat figures."""
        return all(
            re.search(rf"^\s*{process}\s+\S+\s+alive\s+[\d.]+\s+\d+\s+\d+", text, re.M)
            for process in ("logger", "sim_robot", "camera_front", "input")
        )

    def recording_at_rate(text: str) -> bool:
        rate = camera_rate(text)
        return (
            rate is not None
            and 24 <= rate <= 36
            and re.search(r"RECORDING episode \d+ \(\d+\.\d s\)", text) is not None
            and all_alive(text)  # on one screen: a heartbeat can be late on a busy machine
        )

    text = rig.wait_screen(
        "camera/front near 30 Hz while RECORDING, all processes alive", recording_at_rate, 60
    )
    assert re.search(r"^\s*robot/state\s+[\d.]+\s+30\s", text, re.MULTILINE), text
    assert re.search(r"disk: [\d.]+ [KMGT]iB free of [\d.]+ [KMGT]iB", text), text
    assert "[s] start" in text and "[q] quit" in text
    # The web console's address, with the token the web process keeps on this machine.
    url = rig.wait_screen("the web console's address", lambda t: WEB_URL.search(t), 30)
    token = (rig.tmp / "web-tls" / "token").read_text().strip()
    assert WEB_URL.search(url).group(1) == token
    # The robot loop's rate, lateness p99/max, missed deadlines and its scheduling.
    rig.wait_screen(
        "sim_robot's loop timing",
        lambda t: re.search(
            r"^\s*sim_robot\s.*\s[23]\d\.\d\s+[\d.]+/[\d.]+\s+\d+\s+FIFO 60", t, re.M
        ),
        30,
    )


@pytest.mark.slow
def test_dashboard_keys_start_label_stop_and_discard(rig_factory, zenoh_loopback, prefix):
    rig = rig_factory(scripted=False)
    bus = Bus("dashboard-test", prefix, zenoh_loopback)
    sm = SubMaster(bus, [], queued=[topics.EPISODE_STATUS])
    statuses: list[EpisodeStatus] = []

    def wait_status(pred, what: str, timeout: float = 20.0) -> EpisodeStatus:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            sm.update(timeout=0.1)
            statuses.extend(m for _t, _r, m in sm.drain() if isinstance(m, EpisodeStatus))
            for st in statuses:
                if pred(st):
                    return st
        raise AssertionError(f"no {what} on the bus; screen:\n{rig.screen()}\n{rig.errors()}")

    def wait_file(path: Path, present: bool, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while path.exists() != present:
            assert time.monotonic() < deadline, f"{path} present={not present}\n{rig.screen()}"
            time.sleep(0.1)

    try:
        rig.wait_screen(
            "an idle logger and the camera", lambda t: "logger idle" in t and camera_rate(t), 60
        )
        idle = wait_status(lambda st: st.state == "idle", "idle status")
        assert 0 < idle.disk_free_bytes <= idle.disk_total_bytes  # the logger's disk figures
        assert not list(rig.data.glob("episode_*"))

        rig.press("t", *"stack the cubes", "Enter")  # the task for the next episode
        rig.wait_screen("the typed task", lambda t: "next task: stack the cubes" in t)
        rig.press("s")
        started = wait_status(lambda st: st.state == "recording", "recording status")
        assert started.task == "stack the cubes" and started.episode_index == 0
        wait_file(rig.data / "episode_000000.mcap.part", True)
        rig.wait_screen("RECORDING episode 0", lambda t: "RECORDING episode 0" in t)
        rig.press("s")  # again: the logger's reply says why not
        rig.wait_screen(
            "the refusal", lambda t: "> start refused (already_recording): episode 0 is" in t
        )

        rig.press("l")  # label: success
        wait_status(lambda st: "labelled success=True" in st.message, "label answer")
        rig.press("f")  # stop as a failure: overrides the label
        saved = wait_status(lambda st: st.state == "saved", "saved status")
        path = rig.data / "episode_000000.mcap"
        assert saved.path == str(path)
        wait_file(path, True)
        rig.wait_screen("the saved answer", lambda t: "> saved: episode 0" in t)
        with open(path, "rb") as f:
            meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        assert meta["episode"]["task"] == "stack the cubes"
        assert meta["episode"]["success"] == "false"
        assert meta["episode"]["success_source"] == "operator"
        frames = json_counts(meta)["/camera/front"]
        assert frames > 0

        rig.press("s")
        wait_status(lambda st: st.state == "recording" and st.episode_index == 1, "episode 1")
        wait_file(rig.data / "episode_000001.mcap.part", True)
        rig.press("d")  # once only arms it
        rig.wait_screen("the discard prompt", lambda t: "press d again" in t)
        assert (rig.data / "episode_000001.mcap.part").exists()
        rig.press("d")
        wait_status(lambda st: st.state == "discarded" and st.episode_index == 1, "discard")
        wait_file(rig.data / "episode_000001.mcap.part", False)
        assert not (rig.data / "episode_000001.mcap").exists()

        rig.press("q")
        deadline = time.monotonic() + 15
        while rig.session_alive():
            assert time.monotonic() < deadline, f"q did not quit:\n{rig.screen()}"
            time.sleep(0.2)
    finally:
        bus.close()


def json_counts(meta: dict) -> dict[str, int]:
    import json

    return json.loads(meta["episode"]["message_counts"])


class FakeSubMaster:
    """What Watch reads of a SubMaster, filled by hand: counts and receive times."""

    def __init__(self) -> None:
        self.stats: dict[str, TopicStats] = {}
        self.latest: dict[str, object] = {}
        self.recv_ns: dict[str, int] = {}

    def feed(self, topic: str, msg: object, count: int, ago_s: float = 0.0) -> None:
        self.stats.setdefault(topic, TopicStats()).received += count
        self.latest[topic] = msg
        self.recv_ns[topic] = time.time_ns() - int(ago_s * 1e9)

    def __getitem__(self, topic: str) -> object:
        return self.latest.get(topic)

    def age_s(self, topic: str) -> float:
        recv = self.recv_ns.get(topic)
        return float("inf") if recv is None else (time.time_ns() - recv) / 1e9

    def fresh(self, topic: str, max_age_s: float) -> bool:
        return self.age_s(topic) <= max_age_s


def test_warnings_for_dropped_frames_and_a_camera_skewed_from_the_robot_state():
    from teledemo.common.config import load_launch
    from teledemo.common.watch import Watch
    from teledemo.processes.configs.monitor import MonitorConfig
    from teledemo.schemas import CameraFrame, RobotState

    watch = Watch(load_launch(LAUNCH), MonitorConfig())
    watch._started -= 10
    watch._t = time.monotonic() - 1.0
    sm = FakeSubMaster()
    for topic in (topics.camera_topic("front"), topics.camera_topic("wrist"), topics.ROBOT_STATE):
        sm.feed(topic, None, 30)
    sm.stats[topics.camera_topic("wrist")].dropped = 3
    t0 = time.time_ns() - 1_000_000_000
    period = 1_000_000_000 // 30
    for i in range(30):
        state = RobotState(
            robot_type="sim",
            joint_names=[],
            joint_pos=np.zeros(0),
            joint_vel=np.zeros(0),
            ee_pos=np.zeros(3),
            ee_quat=np.zeros(4),
            gripper=0.0,
            stamp_ns=t0 + i * period,
        )
        watch.observe(topics.ROBOT_STATE, 0, state)
        for camera, shift_ms in (("front", 0), ("wrist", 15)):  # wrist: half a period off
            frame = CameraFrame(
                camera=camera,
                width=1,
                height=1,
                jpeg=b"",
                intrinsics=np.zeros(4),
                stamp_ns=t0 + i * period + shift_ms * 1_000_000,
            )
            watch.observe(topics.camera_topic(camera), 0, frame)
    snap = watch.snapshot(sm, {})
    text = "\n".join(snap.warnings)
    assert "camera/wrist: 3 dropped in the last 1 s" in text, text
    assert "nearest robot state" not in text  # 15 ms off: within sync.max_skew_p99_ms (20)
    assert "camera/front" not in text
    # Half a period (17 ms) off, against a 10 ms threshold: told.
    for i in range(30):
        frame = CameraFrame(
            camera="front",
            width=1,
            height=1,
            jpeg=b"",
            intrinsics=np.zeros(4),
            stamp_ns=t0 + i * period + period // 2,
        )
        watch.observe(topics.camera_topic("front"), 0, frame)
    watch.sync.max_skew_p99_ms = 10.0
    text = "\n".join(watch.snapshot(sm, {}).warnings)
    assert re.search(r"camera/front: frames 1[5-7] ms from the nearest robot state", text), text


def test_warnings_for_a_slow_camera_a_stale_stream_and_a_nearly_full_disk():
    from types import SimpleNamespace

    from rich.console import Console

    from teledemo.common.config import load_launch
    from teledemo.common.watch import Watch, render
    from teledemo.processes.configs.monitor import MonitorConfig
    from teledemo.tools.monitor import Dashboard

    launch = load_launch(LAUNCH)
    cfg = MonitorConfig()
    watch = Watch(launch, cfg)
    watch._started -= 10  # past the start-up grace
    watch._t = time.monotonic() - 1.0  # a 1 s interval
    sm = FakeSubMaster()
    sm.feed(topics.camera_topic("front"), None, 20)  # 20 Hz of 30: below 90 %
    sm.feed(topics.camera_topic("wrist"), None, 30, ago_s=5.0)  # nothing for 5 s
    sm.feed(topics.ROBOT_STATE, None, 30)
    status = EpisodeStatus(
        state="recording",
        episode_index=4,
        task="t",
        duration_s=2.0,
        disk_free_bytes=512 << 20,
        disk_total_bytes=100 << 30,
    )
    sm.feed(topics.EPISODE_STATUS, status, 1)
    snap = watch.snapshot(sm, {("m1", "logger"): True, ("m1", "agent"): True})
    rows = {r.topic: r for r in snap.topics}
    assert rows["camera/front"].problem == "SLOW"
    assert rows["camera/wrist"].problem == "STALE"
    assert rows["robot/state"].problem == ""
    assert 19 <= rows["camera/front"].rate_hz <= 21
    text = "\n".join(snap.warnings)
    assert re.search(r"camera/front: (19|20)\.\d Hz, expected 30 Hz", text), text
    assert "camera/wrist: STALE" in text
    assert "disk nearly full: 512.0 MiB free (0.5%)" in text
    assert "process logger on m1: STALLED" in text  # a token, no heartbeat
    assert "agent on m1" not in text  # an agent has a token and no loop: not stalled
    assert "robot/state" not in text
    assert "WARNING disk nearly full" in render(snap)  # the plain-text log says it too

    node = SimpleNamespace(launch=launch, name="monitor-cli", bus=None, running=True)
    dash = Dashboard(node, cfg, keys=False)
    dash.snapshot = snap
    console = Console(record=True, width=160, force_terminal=True, color_system="standard")
    console.print(dash.render())
    ansi = console.export_text(styles=True, clear=False)
    # In bold red: the warnings panel's lines and the stream's row.
    assert re.search(r"\x1b\[1;31m[^\x1b]*camera/front: (19|20)\.\d Hz", ansi), ansi
    assert re.search(r"\x1b\[1;31m[^\x1b]*disk nearly full", ansi), ansi
    assert re.search(r"\x1b\[1;31m\s*camera/wrist\s", ansi), ansi
    plain = console.export_text()
    assert "RECORDING episode 4" in plain and "disk: 512.0 MiB free of 100.0 GiB (0.5%)" in plain


def test_each_machines_clock_offset_shows_and_warns_past_the_threshold():
    from types import SimpleNamespace

    from rich.console import Console

    from teledemo.common.config import load_launch
    from teledemo.common.watch import Watch, render
    from teledemo.processes.configs.monitor import MonitorConfig
    from teledemo.schemas import ClockOffset
    from teledemo.tools.monitor import Dashboard

    launch = load_launch(LAUNCH)  # sync.max_clock_offset_ms: 2 by default
    watch = Watch(launch, MonitorConfig())
    sm = FakeSubMaster()
    for machine, offset_ns in (("cam-pc", 40_020_000), ("robot-pc", -310_000)):
        offset = ClockOffset(
            machine=machine,
            reference="ctl",
            offset_ns=offset_ns,
            uncertainty_ns=150_000,
            rtt_ns=300_000,
            sample_time_ns=1,
        )
        sm.feed(topics.clock_offset_topic(machine), offset, 1, ago_s=0.5)
    snap = watch.snapshot(sm, {})
    text = render(snap)
    assert "clock cam-pc: +40.020 ms ±0.150 from ctl's (0.5 s ago)  OFF" in text, text
    assert "clock robot-pc: -0.310 ms ±0.150 from ctl's (0.5 s ago)\n" in text, text
    assert "WARNING clock of cam-pc: +40.0 ms from ctl's (> 2 ms" in text, text
    assert "clock of robot-pc" not in "\n".join(snap.warnings)

    node = SimpleNamespace(launch=launch, name="monitor-cli", bus=None, running=True)
    dash = Dashboard(node, MonitorConfig(), keys=False)
    dash.snapshot = snap
    console = Console(record=True, width=160, force_terminal=True, color_system="standard")
    console.print(dash.render())
    ansi = console.export_text(styles=True, clear=False)
    assert re.search(r"\x1b\[1;31mclock cam-pc: \+40\.020 ms ±0\.150", ansi), ansi
    assert "clock robot-pc: -0.310 ms ±0.150 from ctl's" in console.export_text()
