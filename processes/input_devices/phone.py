"""The phone: a teleop page on the operator's phone, served by the web process.

The page sends PhoneSamples (on phone/sample) about 50 times a second: the hold-to-move
button, an on-screen stick and lift bar, DeviceOrientation (or a WebXR pose) and a
gripper slider. `PhoneTeleop` turns them into InputState without the bus:

- Hold to move: nothing moves unless the button is held. Each press anchors the
  phone's pose, and the axes are the pose's change since then, so the arm never jumps
  (a rate control, like a stick: tilt by full_tilt_deg for full speed).
- Heartbeat: a held button whose samples stop for hold_timeout_s counts as released.
- Jumps: an orientation that turns by more than max_jump_deg between two samples (a
  sensor glitch, a dropped phone) re-anchors there instead of moving the arm; each axis
  grows by at most max_axis_rate per second. Releasing stops at once.
- Axes in the robot's base frame, facing the way the phone pointed at the press (its
  top, held flat; its back, held upright): x forward (stick up), y left, z up (lift);
  yaw about the vertical, roll about forward, pitch about left, as the phone turns.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from teledemo.common.bus import Bus, SubMaster
from teledemo.schemas import InputState, PhoneSample, topics

DEVICE = "phone"
AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclasses.dataclass
class PhoneConfig:
    """How the phone page's motion becomes device axes."""

    hold_timeout_s: float = 0.2
    """A held button whose samples stop for this long counts as released: the arm holds."""
    full_tilt_deg: float = 30.0
    """Turning the phone this far from where the press anchored it is full deflection."""
    tilt_deadzone_deg: float = 3.0
    """Turns smaller than this move nothing: a hand is never still."""
    xr_full_m: float = 0.10
    """With WebXR: moving the phone this far from the anchor is full deflection."""
    max_jump_deg: float = 60.0
    """An orientation change larger than this between two samples is a glitch: re-anchor."""
    max_axis_rate: float = 10.0
    """Fastest growth of an axis, in full deflections per second (0 to 1 in 0.1 s)."""
    disconnect_s: float = 1.0
    """With no sample for this long the device reports itself disconnected."""


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def orientation_matrix(alpha: float, beta: float, gamma: float) -> np.ndarray:
    """DeviceOrientation's angles (degrees, intrinsic Z-X'-Y'') as the phone's rotation
    from the Earth frame; phone axes: x right, y towards the top, z out of the screen."""
    a, b, g = (math.radians(v) for v in (alpha, beta, gamma))
    return _rz(a) @ _rx(b) @ _ry(g)


def quaternion_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    q = np.array([qw, qx, qy, qz], dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The axis times the angle (radians) of rotation matrix r."""
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9:  # a half turn: any axis of the symmetric part
        axis = np.sqrt(np.maximum(np.diag(r) + 1.0, 0.0) / 2.0)
        norm = float(np.linalg.norm(axis))
    return axis / norm * angle


# WebXR's local space (x right, y up, z towards the user) as a z-up frame (x right, y
# away from the user, z up), the frame DeviceOrientation's angles are in (x east, y north).
XR_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def heading_frame(rot: np.ndarray) -> np.ndarray:
    """Rows: forward, left and up, for a phone whose axes (columns of `rot`, in a z-up
    world frame) are these: forward is where its top points, level (held flat), or where
    its back faces (held upright, or in WebXR, looking through its camera)."""
    top, back = rot[:, 1], -rot[:, 2]
    forward = top if math.hypot(top[0], top[1]) >= math.hypot(back[0], back[1]) else back
    forward = np.array([forward[0], forward[1], 0.0])
    forward /= max(float(np.linalg.norm(forward)), 1e-9)
    up = np.array([0.0, 0.0, 1.0])
    return np.array([forward, np.cross(up, forward), up])


class PhoneTeleop:
    """Phone samples in, InputState out; no bus. One page drives at a time: the one whose
    button went down first, until it lets go."""

    def __init__(self, cfg: PhoneConfig):
        self.cfg = cfg
        self.jumps = 0
        """Orientation glitches re-anchored instead of followed."""
        self._sample: PhoneSample | None = None
        self._sample_t = -math.inf
        self._driver = ""
        self._anchor_rot: np.ndarray | None = None
        self._anchor_pos: np.ndarray | None = None
        self._heading = np.eye(3)
        """The robot's axes as the phone was held at the press (rows: forward, left, up)."""
        self._last_rot: np.ndarray | None = None
        self._axes = dict.fromkeys(AXES, 0.0)
        self._axes_t = 0.0

    def update(self, sample: PhoneSample, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        driving = self._driver and self.holding(now)
        if driving and sample.client != self._driver:
            return  # another page, while this one drives: ignored
        pressed = sample.held and not driving
        self._sample, self._sample_t = sample, now
        self._driver = sample.client
        rot, pos = self._pose(sample)
        if not sample.held:
            self._anchor_rot = self._anchor_pos = None
        elif pressed:
            self._anchor(rot, pos)
        elif rot is not None and self._anchor_rot is None:  # the sensor came in mid-press
            self._anchor_rot, self._heading = rot, heading_frame(rot)
            self._anchor_pos = pos
        elif rot is not None and self._last_rot is not None:
            turned = math.degrees(float(np.linalg.norm(rotation_vector(self._last_rot.T @ rot))))
            if turned > self.cfg.max_jump_deg:
                self.jumps += 1
                self._anchor(rot, pos)
        self._last_rot = rot

    def _anchor(self, rot: np.ndarray | None, pos: np.ndarray | None) -> None:
        self._anchor_rot, self._anchor_pos = rot, pos
        self._heading = heading_frame(rot) if rot is not None else np.eye(3)
        self._axes = dict.fromkeys(AXES, 0.0)

    @staticmethod
    def _pose(sample: PhoneSample) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(the phone's axes in a z-up world frame, its position there in metres: WebXR
        only)."""
        if len(sample.xr_pose) == 7:
            p, q = sample.xr_pose[:3], sample.xr_pose[3:]
            return XR_TO_Z_UP @ quaternion_matrix(*q), XR_TO_Z_UP @ np.array(p, dtype=float)
        if len(sample.orientation) == 3 and all(math.isfinite(v) for v in sample.orientation):
            return orientation_matrix(*sample.orientation), None
        return None, None

    def holding(self, now: float) -> bool:
        """The button is held, and its samples keep coming."""
        return (
            self._sample is not None
            and self._sample.held
            and now - self._sample_t <= self.cfg.hold_timeout_s
        )

    def state(self, now: float | None = None) -> InputState:
        """The device's state now: zero axes unless the button is held and samples come."""
        now = time.monotonic() if now is None else now
        sample = self._sample
        connected = sample is not None and now - self._sample_t <= self.cfg.disconnect_s
        held = self.holding(now)
        target = self._target(sample) if held else dict.fromkeys(AXES, 0.0)
        dt = max(0.0, now - self._axes_t)
        self._axes_t = now
        step = self.cfg.max_axis_rate * dt
        for axis, want in target.items():
            have = self._axes[axis]
            if held and abs(want) > abs(have):  # growing: bounded; shrinking: at once
                want = have + max(-step, min(step, want - have))
            self._axes[axis] = want
        axes = dict(self._axes)
        if sample is not None:
            axes["gripper"] = min(1.0, max(0.0, float(sample.gripper)))
        return InputState(
            device=DEVICE,
            connected=connected,
            axes=axes,
            buttons={"enable": held},
            stamp_ns=sample.stamp_ns if sample is not None and held else 0,
        )

    def _target(self, sample: PhoneSample) -> dict[str, float]:
        cfg = self.cfg
        rot, pos = self._pose(sample)
        out = dict.fromkeys(AXES, 0.0)
        if pos is not None and self._anchor_pos is not None:
            moved = self._heading @ (pos - self._anchor_pos)
            for axis, value in zip(AXES[:3], moved, strict=True):
                out[axis] = _clip(value / cfg.xr_full_m)
        else:
            sx, sy = (float(v) if math.isfinite(v) else 0.0 for v in sample.stick)
            lift = float(sample.lift) if math.isfinite(sample.lift) else 0.0
            out["x"], out["y"], out["z"] = _clip(sy), _clip(-sx), _clip(lift)
        if rot is not None and self._anchor_rot is not None:
            # The turn since the press, about the robot's axes as the phone was held then:
            # yaw about the vertical, roll about where it pointed, pitch about its left.
            turn = np.degrees(self._heading @ rotation_vector(rot @ self._anchor_rot.T))
            for axis, deg in zip(AXES[3:], turn, strict=True):
                if abs(deg) < cfg.tilt_deadzone_deg:
                    continue
                out[axis] = _clip(math.copysign(abs(deg) - cfg.tilt_deadzone_deg, deg)
                                  / (cfg.full_tilt_deg - cfg.tilt_deadzone_deg))  # fmt: skip
        return out


def _clip(v: float) -> float:
    return max(-1.0, min(1.0, float(v)))


class PhoneDevice:
    """The input process's `phone` device: PhoneTeleop fed from phone/sample."""

    def __init__(self, cfg: PhoneConfig, bus: Bus):
        self.quit = False
        self.teleop = PhoneTeleop(cfg)
        self._sm = SubMaster(bus, [], queued=[topics.PHONE_SAMPLE])
        self._was_held = False

    def wait(self, timeout: float) -> bool:
        """True when samples came (or the hold timed out: the arm must stop now)."""
        got = self._sm.update(timeout=min(timeout, self.teleop.cfg.hold_timeout_s / 4))
        for _topic, _recv, msg in self._sm.drain():
            if isinstance(msg, PhoneSample):
                self.teleop.update(msg)
        held = self.teleop.holding(time.monotonic())
        changed = held != self._was_held
        self._was_held = held
        return bool(got) or changed

    def read(self) -> InputState:
        return self.teleop.state()

    def close(self) -> None:
        self._sm.close()
