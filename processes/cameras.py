"""cameras: publishes JPEG frames from sim cameras or real (OpenCV) cameras.

Sim cameras (`source: sim`) render the published sim state offscreen; each frame carries
the stamp_ns of the SimState it shows, so in simulation an image and the robot state it
belongs to have the same stamp. Rendering is MuJoCo on EGL (on a machine with no GPU,
Mesa's CPU driver) with shadows, reflections and multisampling off: with them on, a 640x480
frame costs about ten times as much on the CPU.

Real cameras (`source:` a device index, a /dev/video path, a video file or an RTSP/HTTP
URL) are read by OpenCV on a thread each, stamped when the frame is grabbed, not when it
is published. A camera that fails reconnects with backoff and says so; the process
carries on. Every camera publishes camera/<name>/health once a second.
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from teledemo.common import node as node_lib
from teledemo.common.bus import SubMaster
from teledemo.processes.configs.cameras import CamerasConfig, CameraSpec
from teledemo.schemas import CameraFrame, CameraHealth, SimState, topics

if TYPE_CHECKING:
    import cv2
    import mujoco


def import_backends() -> None:
    """Set the renderer's environment, then import OpenCV and MuJoCo, which reads MUJOCO_GL
    when it is imported: importing this module changes no variable and loads neither."""
    global cv2, mujoco
    os.environ.setdefault("MUJOCO_GL", "egl")
    # Mesa's llvmpipe: rasterizing on the calling thread costs less CPU in total than its
    # worker threads (about 10 ms against 14-18 ms a 640x480 frame here), and a rig runs one
    # camera process per camera to use the cores.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import cv2
    import mujoco


CONFIG_CLASS = CamerasConfig


class SimCamera:
    def __init__(self, model: mujoco.MjModel, spec: CameraSpec, cfg: CamerasConfig):
        self.spec = spec
        names = [model.camera(i).name for i in range(model.ncam)]
        if spec.name not in names:
            raise ValueError(
                f"camera {spec.name!r} is not in the model (it has {', '.join(names)})"
            )
        self.cam_id = model.camera(spec.name).id
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, spec.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, spec.height)
        self.renderer = mujoco.Renderer(model, spec.height, spec.width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(cfg.shadows)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(cfg.reflections)
        fovy = math.radians(model.cam_fovy[self.cam_id])
        f = 0.5 * spec.height / math.tan(fovy / 2)
        self.intrinsics = np.array([f, f, spec.width / 2, spec.height / 2])
        self.period_s = 1.0 / spec.rate_hz
        self.last_sim_time = -1.0
        self.frames = 0
        self.dropped = 0
        self.skipped = 0
        """Due states left unrendered because a newer one was waiting (fallen behind)."""
        self.due_states = 0
        """States due for a frame, rendered or skipped: each frame's frame_index, so a
        gap in the recorded frame_index is a skipped state."""

    def _due(self, last: float, sim_time: float) -> bool:
        """Decimate by simulated time, which advances exactly one control period per state
        (wall-clock stamps jitter). A reset sends sim time back: render at once."""
        elapsed = sim_time - last
        return last < 0 or elapsed < 0 or elapsed >= self.period_s - 1e-6

    def pick(self, sim_times: list[float]) -> int | None:
        """Of the states waiting (in order), the one to render: the newest that is due.
        A camera that keeps up has at most one due state waiting and renders each; one
        that fell behind skips to the newest, so its frame shows the robot as it is now,
        and counts the due states it skipped."""
        chosen, last = None, self.last_sim_time
        for k, sim_time in enumerate(sim_times):
            elapsed = sim_time - last
            if last >= 0 and elapsed > 1.5 * self.period_s:
                self.dropped += round(elapsed / self.period_s) - 1  # states that never came
            if self._due(last, sim_time):
                if chosen is not None:
                    self.skipped += 1
                    self.due_states += 1
                chosen, last = k, sim_time
        return chosen

    def render(self, data: mujoco.MjData, stamp_ns: int) -> CameraFrame:
        self.last_sim_time = data.time
        self.due_states += 1
        self.renderer.update_scene(data, camera=self.cam_id)
        rgb = self.renderer.render()
        ok, jpeg = cv2.imencode(
            ".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.spec.jpeg_quality]
        )
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for camera {self.spec.name}")
        self.frames += 1
        return CameraFrame(
            stamp_ns=stamp_ns,
            camera=self.spec.name,
            width=self.spec.width,
            height=self.spec.height,
            jpeg=jpeg.tobytes(),
            intrinsics=self.intrinsics,
            frame_index=self.due_states,
        )


def default_intrinsics(width: int, height: int) -> np.ndarray:
    f = 0.5 * width / math.tan(math.radians(60.0) / 2)
    return np.array([f, f, width / 2, height / 2])


def open_capture(spec: CameraSpec) -> cv2.VideoCapture:
    source: int | str = int(spec.source) if spec.source.isdigit() else spec.source
    # Bounded waits: a network stream that stops must fail the read, not hang it.
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 5000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 5000]
    cap = cv2.VideoCapture(source, cv2.CAP_ANY, params)
    if cap.isOpened() and (isinstance(source, int) or source.startswith("/dev/")):
        if spec.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*spec.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, spec.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, spec.height)
        cap.set(cv2.CAP_PROP_FPS, spec.rate_hz)
    return cap


class RealCamera:
    """One OpenCV source on its own thread: grab, stamp, encode, publish; reconnect."""

    def __init__(self, spec: CameraSpec, node: node_lib.Node):
        self.spec = spec
        self.node = node
        self.topic = topics.camera_topic(spec.name)
        node.pm.declare(self.topic, bulk=True)  # declared here, used from the thread
        self.state = "connecting"
        self.message = ""
        self.frames = 0
        self.dropped = 0
        self.reconnects = 0
        self._stamps: list[float] = []
        self._lock = threading.Lock()
        self.is_file = os.path.isfile(spec.source) or (
            "://" not in spec.source and not spec.source.isdigit()
            and not spec.source.startswith("/dev/")
        )  # fmt: skip
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _set(self, state: str, message: str = "") -> None:
        if state != self.state or message != self.message:
            log = (
                self.node.log.warning if state in ("reconnecting", "ended") else self.node.log.info
            )
            log("camera %s (%s): %s%s", self.spec.name, self.spec.source, state,
                f": {message}" if message else "")  # fmt: skip
        self.state, self.message = state, message

    def _run(self) -> None:
        backoff = 0.5
        while self.node.running:
            cap = open_capture(self.spec)
            if not cap.isOpened():
                cap.release()
                self._set("reconnecting", f"cannot open; next try in {backoff:.1f} s")
                self.reconnects += 1
                time.sleep(backoff)
                backoff = min(self.spec.reconnect_max_s, backoff * 2)
                continue
            backoff = 0.5
            fps = cap.get(cv2.CAP_PROP_FPS) if self.is_file else 0.0
            period = 1.0 / (fps if fps and fps > 0 else self.spec.rate_hz)
            self._set("streaming")
            frames_before = self.frames
            ended = self._stream(cap, period)
            cap.release()
            if ended and self.is_file and not self.spec.loop:
                self._set("ended", f"end of file after {self.frames} frames")
                return
            if ended and self.is_file and self.frames > frames_before:
                continue  # a looping file that could not rewind: reopen it at once
            if self.node.running:
                self._set("reconnecting", "source stopped delivering frames")
                self.reconnects += 1
                time.sleep(backoff)

    def _stream(self, cap: cv2.VideoCapture, period: float) -> bool:
        """Read until the source fails; True when it ended (end of file)."""
        next_t = time.monotonic()
        last_stamp = None
        v4l2 = not self.is_file and cap.getBackendName() == "V4L2"
        while self.node.running:
            if self.is_file:  # a file plays at its own fps, not as fast as it decodes
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                next_t = max(next_t + period, time.monotonic() - period)
            if not cap.grab():
                # A looping file rewinds at once and keeps its pace: reopening it as a
                # failed source cost 0.5 s of backoff, a gap at every pass.
                if not (self.is_file and self.spec.loop and self._rewind(cap)):
                    return True
            stamp = time.time_ns()  # capture time: right after the grab
            if v4l2:
                # V4L2 gives the driver's buffer time (CLOCK_MONOTONIC, ms): closer to the
                # exposure than our grab. Used when it is plausible (within 0.5 s before).
                buffer_ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                if buffer_ms > 0:
                    mono_to_wall = time.time_ns() - time.monotonic_ns()
                    corrected = int(buffer_ms * 1e6) + mono_to_wall
                    if 0 <= stamp - corrected < 500_000_000:
                        stamp = corrected
            ok, image = cap.retrieve()
            if not ok or image is None:
                return False
            if last_stamp is not None:
                gap = (stamp - last_stamp) / 1e9
                if gap > 1.5 * period:
                    self.dropped += round(gap / period) - 1
            last_stamp = stamp
            ok, jpeg = cv2.imencode(
                ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.spec.jpeg_quality]
            )
            if not ok:
                continue
            h, w = image.shape[:2]
            intr = (
                np.array(self.spec.intrinsics) if self.spec.intrinsics else default_intrinsics(w, h)
            )
            self.frames += 1
            with self._lock:
                self._stamps.append(time.monotonic())
            self.node.pm.send(
                self.topic,
                CameraFrame(stamp_ns=stamp, camera=self.spec.name, width=w, height=h,
                            jpeg=jpeg.tobytes(), intrinsics=intr, frame_index=self.frames),
            )  # fmt: skip
        return False

    def _rewind(self, cap: cv2.VideoCapture) -> bool:
        """Back to the first frame of a file, grabbed; False if it cannot be (an empty
        file, or a container that cannot seek): then it is reopened."""
        return bool(cap.set(cv2.CAP_PROP_POS_FRAMES, 0)) and cap.grab()

    def rate_hz(self) -> float:
        now = time.monotonic()
        with self._lock:
            self._stamps = [t for t in self._stamps if now - t <= 2.0]
            stamps = list(self._stamps)
        if len(stamps) < 2 or now - stamps[-1] > 1.0:
            return 0.0
        return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def skipped_note(cam: SimCamera) -> str:
    if not cam.skipped:
        return ""
    return f"fell behind: skipped {cam.skipped} states to render the newest"


def publish_health(node: node_lib.Node, cams: list, rates: dict[str, float]) -> None:
    for cam in cams:
        real = isinstance(cam, RealCamera)
        node.pm.send(
            topics.camera_health_topic(cam.spec.name),
            CameraHealth(
                camera=cam.spec.name,
                source=cam.spec.source,
                state=cam.state if real else "streaming",
                rate_hz=cam.rate_hz() if real else rates.get(cam.spec.name, 0.0),
                frames=cam.frames,
                dropped=cam.dropped,
                reconnects=cam.reconnects if real else 0,
                message=cam.message if real else skipped_note(cam),
            ),
        )


def render_newest(
    node: node_lib.Node, model, data, sims: list[SimCamera], states: list[SimState]
) -> None:
    """Render, for each camera, the state it picks of those waiting (SimCamera.pick), in
    the states' order, each state's pose set once for every camera that picked it."""
    picks: dict[int, list[SimCamera]] = {}
    times = [s.sim_time for s in states]
    for cam in sims:
        k = cam.pick(times)
        if k is not None:
            picks.setdefault(k, []).append(cam)
    for k in sorted(picks):
        state = states[k]
        data.qpos[:] = state.qpos
        data.time = state.sim_time
        if model.nmocap and state.mocap_pos.size == 3 * model.nmocap:
            data.mocap_pos[:] = state.mocap_pos.reshape(-1, 3)
            data.mocap_quat[:] = state.mocap_quat.reshape(-1, 4)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        for cam in picks[k]:
            node.pm.send(topics.camera_topic(cam.spec.name), cam.render(data, state.stamp_ns))


def main(argv: list[str] | None = None) -> None:
    import_backends()
    from teledemo.processes.drivers.sim_model import load_model

    node, cfg = node_lib.start("cameras", CamerasConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        sim_specs = [c for c in cfg.cameras if c.is_sim]
        model = load_model(cfg.model) if sim_specs else None
        if model is not None:
            model.vis.quality.offsamples = cfg.multisample
        data = mujoco.MjData(model) if model is not None else None
        try:
            sims = [SimCamera(model, spec, cfg) for spec in sim_specs]
        except ValueError as exc:
            node.log.error("%s: %s.cameras: %s", node.launch.path, node.name, exc)
            raise SystemExit(2) from None
        for cam in sims:
            node.pm.declare(topics.camera_topic(cam.spec.name), bulk=True)
        reals = [RealCamera(spec, node) for spec in cfg.cameras if not spec.is_sim]
        # Queued, not latest-only: a camera that keeps up renders every state due; one
        # that fell behind (a busy or paused machine) skips to the newest due state and
        # counts the rest (SimCamera.pick), so its frames are never older than the render.
        sm = SubMaster(
            node.bus, [], queued=[topics.SIM_STATE] if sims else [], queue_size=cfg.max_backlog
        )
        node.log.info(
            "cameras: %s",
            ", ".join(
                f"{c.name} ({c.source}) {c.width}x{c.height}@{c.rate_hz:g}" for c in cfg.cameras
            ),
        )
        next_health = time.monotonic() + 1.0
        sim_counts = {c.spec.name: 0 for c in sims}
        last_health = time.monotonic()
        while node.running:
            sm.update(timeout=0.1)
            node.heartbeat(invalid_messages=sm.invalid_total)
            now = time.monotonic()
            if now >= next_health:
                elapsed = now - last_health
                rates = {c.spec.name: (c.frames - sim_counts[c.spec.name]) / elapsed for c in sims}
                sim_counts = {c.spec.name: c.frames for c in sims}
                last_health = now
                publish_health(node, [*sims, *reals], rates)
                next_health = now + 1.0
            states = []
            for _topic, _recv_ns, state in sm.drain():
                if not isinstance(state, SimState):
                    continue
                if state.qpos.shape != (model.nq,):
                    node.log.warning(
                        "sim state has %s qpos, model has %d: dropped", state.qpos.shape, model.nq
                    )
                    continue
                states.append(state)
            render_newest(node, model, data, sims, states)


if __name__ == "__main__":
    main()
