"""The launch.yaml section of the cameras (processes/cameras.py):
its config dataclass, importable without the process."""

from __future__ import annotations

import dataclasses

from teledemo.schemas import topics


@dataclasses.dataclass
class CameraSpec:
    """One camera: its name (for sim: the MJCF camera), source, resolution, rate, quality."""

    name: str
    source: str = "sim"
    """sim, a device index ("0"), a /dev/video path, a video file, or an rtsp:// http:// URL."""
    width: int = 640
    height: int = 480
    rate_hz: float = 30.0
    """Sim: render rate. Real: the fps asked of the device (a file plays at its own fps)."""
    jpeg_quality: int = 90
    fourcc: str = ""
    """Real: ask the device for this pixel format, e.g. MJPG (most USB cameras need it
    for 640x480 at 30 fps)."""
    intrinsics: list[float] = dataclasses.field(default_factory=list)
    """Real: [fx, fy, cx, cy]. Empty: a 60 degree horizontal field of view, centred."""
    loop: bool = False
    """Real, files: start again at the end (else the camera reports `ended`)."""
    reconnect_max_s: float = 10.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera {self.name}: width and height must be positive")
        if not self.rate_hz > 0:
            raise ValueError(f"camera {self.name}: rate_hz must be positive, got {self.rate_hz}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"camera {self.name}: jpeg_quality must be 1..100")
        if self.intrinsics and len(self.intrinsics) != 4:
            raise ValueError(f"camera {self.name}: intrinsics must be [fx, fy, cx, cy]")
        if self.fourcc and len(self.fourcc) != 4:
            raise ValueError(f"camera {self.name}: fourcc must be 4 characters, like MJPG")

    @property
    def is_sim(self) -> bool:
        return self.source == "sim"


@dataclasses.dataclass
class CamerasConfig:
    """Cameras: sim ones rendered from sim/state, real ones read with OpenCV."""

    model: str = "arm_table"
    cameras: list[CameraSpec] = dataclasses.field(default_factory=lambda: [CameraSpec("front")])
    shadows: bool = False
    reflections: bool = False
    multisample: int = 0
    """Offscreen MSAA samples (MuJoCo's default is 4; each costs a lot on a CPU)."""
    max_backlog: int = 30
    """Sim states waiting to be rendered before the oldest are dropped (and counted)."""

    def published_rates(self) -> dict[str, float]:
        """Each camera's topic at its configured rate: what the sync checks expect."""
        return {topics.camera_topic(cam.name): cam.rate_hz for cam in self.cameras}


CONFIG_CLASS = CamerasConfig
