"""cameras: renders the published sim state offscreen and publishes JPEG frames.

Each frame carries the stamp_ns of the SimState it shows, so in simulation an image and
the robot state it belongs to have the same stamp. Rendering is MuJoCo on EGL (Mesa's
CPU driver here) with shadows, reflections and multisampling off: with them on, a
640x480 frame costs about ten times as much (shared/NOTES.md).
"""

from __future__ import annotations

import dataclasses
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe: rasterizing on the calling thread costs less CPU in total than its
# worker threads (about 10 ms against 14-18 ms a 640x480 frame here), and a rig runs one
# camera process per camera to use the cores.
os.environ.setdefault("LP_NUM_THREADS", "0")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from teledemo.common import node as node_lib  # noqa: E402
from teledemo.common.bus import SubMaster  # noqa: E402
from teledemo.processes.sim_model import load_model  # noqa: E402
from teledemo.schemas import CameraFrame, SimState, topics  # noqa: E402


@dataclasses.dataclass
class CameraSpec:
    """One camera of the scene: the MJCF camera name, its resolution, rate and quality."""

    name: str
    width: int = 640
    height: int = 480
    rate_hz: float = 30.0
    jpeg_quality: int = 90

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name}: width and height must be positive")
        if not self.rate_hz > 0:
            raise ValueError(f"camera {self.name}: rate_hz must be positive, got {self.rate_hz}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"camera {self.name}: jpeg_quality must be 1..100")


@dataclasses.dataclass
class CamerasConfig:
    """Sim cameras rendered from sim/state."""

    model: str = "arm_table"
    cameras: list[CameraSpec] = dataclasses.field(default_factory=lambda: [CameraSpec("front")])
    shadows: bool = False
    reflections: bool = False
    max_backlog: int = 30
    """Sim states waiting to be rendered before the oldest are dropped (and counted)."""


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

    def due(self, sim_time: float) -> bool:
        """Decimate by simulated time, which advances exactly one control period per state
        (wall-clock stamps jitter). A reset sends sim time back: render at once."""
        elapsed = sim_time - self.last_sim_time
        return elapsed < 0 or elapsed >= self.period_s - 1e-6

    def render(self, data: mujoco.MjData, stamp_ns: int) -> CameraFrame:
        self.last_sim_time = data.time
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
            frame_index=self.frames,
        )


def main(argv: list[str] | None = None) -> None:
    node, cfg = node_lib.start("cameras", CamerasConfig, argv)
    with node:  # closes the bus on any exit, exceptions included
        model = load_model(cfg.model)
        data = mujoco.MjData(model)
        try:
            cams = [SimCamera(model, spec, cfg) for spec in cfg.cameras]
        except ValueError as exc:
            node.log.error("%s: %s.cameras: %s", node.launch.path, node.name, exc)
            raise SystemExit(2) from None
        # Queued, not latest-only: after a stall (this VM pauses now and then) the backlog is
        # rendered late rather than skipped, so no state goes without its frames.
        sm = SubMaster(node.bus, [], queued=[topics.SIM_STATE], queue_size=cfg.max_backlog)
        node.log.info(
            "rendering %s",
            ", ".join(f"{c.name} {c.width}x{c.height}@{c.rate_hz:g}" for c in cfg.cameras),
        )
        while node.running:
            sm.update(timeout=0.1)
            node.heartbeat(invalid_messages=sm.invalid_total)
            for _topic, _recv_ns, state in sm.drain():
                if not isinstance(state, SimState):
                    continue
                if state.qpos.shape != (model.nq,):
                    node.log.warning(
                        "sim state has %s qpos, model has %d: dropped", state.qpos.shape, model.nq
                    )
                    continue
                data.qpos[:] = state.qpos
                data.time = state.sim_time
                if model.nmocap and state.mocap_pos.size == 3 * model.nmocap:
                    data.mocap_pos[:] = state.mocap_pos.reshape(-1, 3)
                    data.mocap_quat[:] = state.mocap_quat.reshape(-1, 4)
                mujoco.mj_kinematics(model, data)
                mujoco.mj_camlight(model, data)
                for cam in cams:
                    if cam.due(state.sim_time):
                        frame = cam.render(data, state.stamp_ns)
                        node.pm.send(topics.camera_topic(cam.spec.name), frame)


if __name__ == "__main__":
    main()
