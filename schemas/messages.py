"""Every message type teledemo sends, each defined once with its version.

Bump VERSION when a field changes meaning or shape: old readers then refuse new data with
a clear CodecError instead of misreading it. Topics (keys under the rig prefix) are in
schemas/topics.py.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

import numpy as np

from teledemo.schemas.codec import Message, register


def _empty() -> np.ndarray:
    return np.zeros(0)


def _numeric_1d(**arrays: np.ndarray) -> str | None:
    """Why one of these arrays is not a flat array of numbers, or None."""
    for name, arr in arrays.items():
        if arr.ndim != 1 or arr.dtype.kind not in "fiu":
            return f"{name} must be a 1-D array of numbers, got {arr.dtype} {arr.shape}"
    return None


@register
@dataclasses.dataclass(kw_only=True)
class InputState(Message):
    """One device's state. Axes are normalized to [-1, 1]; buttons are held (True) or not.

    joints: a leader arm's joint positions as its driver reports them (LeRobot's
    `get_action()` keys and units, e.g. `shoulder_pan.pos` in degrees); empty for others.
    """

    SCHEMA = "input_state"
    VERSION = 2  # 2: joints

    device: str
    connected: bool = True
    axes: dict[str, float] = field(default_factory=dict)
    buttons: dict[str, bool] = field(default_factory=dict)
    joints: dict[str, float] = field(default_factory=dict)

    def check(self) -> str | None:
        for name, values in (("axes", self.axes), ("joints", self.joints)):
            if not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values.values()
            ):
                return f"{name} must be numbers"
        if not all(isinstance(v, bool) for v in self.buttons.values()):
            return "buttons must be true or false"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class RobotCommand(Message):
    """What the robot should do now. `mode` says which of the fields is in force.

    Rates, not steps, so the sender and the driver may each run at any rate: the driver
    integrates them over its own control period. ee_velocity: [vx, vy, vz] m/s and
    [wx, wy, wz] rad/s of the end effector, in the base frame. joint_velocity: per joint,
    in the robot's joint units (RobotState.joint_units) per second. joint_target: absolute
    joint positions in those units, approached within the driver's speed limit.
    base_velocity: [v m/s, w rad/s]. gripper: 0 open .. 1 closed, absolute; a robot whose
    gripper is one of its joints (LeRobot arms) takes it in the joint arrays instead.
    """

    SCHEMA = "robot_command"
    VERSION = 4  # 4: joint_names
    MODES = ("ee_velocity", "joint_velocity", "joint_target", "base_velocity")

    mode: str
    ee_velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    joint_velocity: np.ndarray = field(default_factory=_empty)
    joint_target: np.ndarray = field(default_factory=_empty)
    base_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    gripper: float = 0.0
    pan_tilt: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Camera pan and tilt rates in rad/s, for rigs with a pan-tilt head."""
    valid_for_s: float = 0.0
    """How long after it arrives the command stays in force; then the driver holds unless
    a newer one came. 0: until the driver's own command timeout."""
    input_stamp_ns: int = 0
    """stamp_ns of the input state this command was made from: event-to-command latency."""
    joint_names: list[str] = field(default_factory=list)
    """The joint each value of joint_velocity / joint_target is for, in order (RobotState's
    joint_names); empty: the driver's own order. A driver rejects a joint command whose
    names are not its own, so a command made for another robot never moves this one."""

    def check(self) -> str | None:
        if self.mode not in self.MODES:
            return f"mode {self.mode!r} is not one of {', '.join(self.MODES)}"
        if self.valid_for_s < 0:
            return f"valid_for_s must not be negative, got {self.valid_for_s}"
        if not all(isinstance(n, str) for n in self.joint_names):
            return "joint_names must be strings"
        return _numeric_1d(
            ee_velocity=self.ee_velocity, joint_velocity=self.joint_velocity,
            joint_target=self.joint_target, base_velocity=self.base_velocity,
            pan_tilt=self.pan_tilt,
        )  # fmt: skip


@register
@dataclasses.dataclass(kw_only=True)
class RobotState(Message):
    """Measured robot state, stamped when it was read. ee_quat is [w, x, y, z].

    base_pose is [x, y, yaw] for mobile robots and empty for fixed ones (in sim it is the
    true pose, which is also the odometry). A robot without kinematics in teledemo (LeRobot
    arms) reports ee_pos zeros and ee_quat [1, 0, 0, 0].
    """

    SCHEMA = "robot_state"
    VERSION = 5  # 4: joint_units; 5: loop_lateness_ms, loop_missed_deadlines

    robot_type: str
    joint_names: list[str]
    joint_units: list[str] = field(default_factory=list)
    """The unit of each joint's position, one per joint name: "rad" (sim arm), "deg",
    "-100..100" or "0..100" (LeRobot's normalized ranges); velocities are in it per second.
    Empty: not stated."""
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    ee_pos: np.ndarray
    joint_effort: np.ndarray = field(default_factory=_empty)
    """Joint torques or forces the actuators apply (N m or N), where the driver knows them."""
    ee_quat: np.ndarray
    gripper: float
    base_pose: np.ndarray = field(default_factory=_empty)
    base_velocity: np.ndarray = field(default_factory=_empty)
    """Mobile bases: measured [v m/s, w rad/s] in the base frame (odometry twist)."""
    joint_target: np.ndarray = field(default_factory=_empty)
    """The joint positions the driver is servoing to (for Cartesian commands: the IK
    solution), one per joint name; empty where the driver does not know them. Exported
    as the joint-space action of a Cartesian rig."""
    rejected_commands: int = 0
    command_input_stamp_ns: int = 0
    """input_stamp_ns of the last command applied, and when the driver received it: the
    device-event-to-robot latency can be measured from the recording itself."""
    command_recv_ns: int = 0
    loop_lateness_ms: float = 0.0
    """How late the driver's tick that read this state began, against its absolute
    schedule: the control loop's jitter, recorded with every sample."""
    loop_missed_deadlines: int = 0
    """The driver's count of ticks begun over 10% of a period late, since it started."""

    def check(self) -> str | None:
        bad = _numeric_1d(joint_pos=self.joint_pos, joint_vel=self.joint_vel,
                          ee_pos=self.ee_pos, ee_quat=self.ee_quat)  # fmt: skip
        if bad:
            return bad
        n = len(self.joint_names)
        if self.joint_pos.shape != (n,) or self.joint_vel.shape != (n,):
            return f"joint arrays must have one value per joint name ({n})"
        if self.ee_pos.shape != (3,) or self.ee_quat.shape != (4,):
            return "ee_pos must have 3 values and ee_quat 4"
        if self.joint_target.size and self.joint_target.shape != (n,):
            return f"joint_target must be empty or have one value per joint name ({n})"
        if self.joint_units and len(self.joint_units) != n:
            return f"joint_units must be empty or have one unit per joint name ({n})"
        if not all(isinstance(u, str) for u in [*self.joint_names, *self.joint_units]):
            return "joint_names and joint_units must be strings"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class RobotStatus(Message):
    """The driver's health, safety and scene, once a second and whenever it changes.

    limit_hits counts every time a safety limit changed a command, by kind:
    nonfinite (rejected), invalid (rejected), estop (ignored while engaged), expired
    (dropped: it arrived already past its valid_for_s), disconnected (ignored: the robot
    could not be reached), joint_limit, workspace, velocity (clamped), watchdog (held for
    lack of commands); and what went wrong on a real robot's bus: bus_error (a read or
    write failed), port_lost (the robot went away; the driver keeps reconnecting).
    """

    SCHEMA = "robot_status"
    VERSION = 3  # 2: connected; 3: loop_missed_deadlines

    robot_type: str
    estop: bool = False
    connected: bool = True
    """False while the driver cannot reach the robot (its port is gone): it publishes no
    robot/state then, and reconnects when the robot returns."""
    watchdog_active: bool = False
    limit_hits: dict[str, int] = field(default_factory=dict)
    real_time_factor: float = 1.0
    loop_hz: float = 0.0
    loop_jitter_p99_ms: float = 0.0
    loop_missed_deadlines: int = 0
    """Control ticks begun over 10% of a period past their deadline, since the start."""
    scene_seed: int = -1
    task_success: bool | None = None
    objects: dict[str, list[float]] = field(default_factory=dict)
    """Object positions [x, y, z] in the world, for sims (the scripted operator uses them)."""


@register
@dataclasses.dataclass(kw_only=True)
class EStop(Message):
    """Engage (freeze the robot where it is) or clear the emergency stop."""

    SCHEMA = "estop"
    VERSION = 1

    engaged: bool
    reason: str = ""


@register
@dataclasses.dataclass(kw_only=True)
class SimState(Message):
    """What a sim camera needs to render the scene exactly as the robot saw it."""

    SCHEMA = "sim_state"
    VERSION = 1

    model: str
    sim_time: float
    qpos: np.ndarray
    mocap_pos: np.ndarray = field(default_factory=_empty)
    mocap_quat: np.ndarray = field(default_factory=_empty)

    def check(self) -> str | None:
        return _numeric_1d(qpos=self.qpos, mocap_pos=self.mocap_pos, mocap_quat=self.mocap_quat)


@register
@dataclasses.dataclass(kw_only=True)
class ControlSource(Message):
    """Who is in control of the robot, from the mapper: with every command it sends, and
    at each switch. source: policy | human | paused. device: the operator device in
    control (source human). reason: why the last switch happened. interventions: the
    takeovers from the policy since the mapper started."""

    SCHEMA = "control_source"
    VERSION = 1

    source: str
    device: str = ""
    reason: str = ""
    interventions: int = 0

    def check(self) -> str | None:
        if self.source not in ("policy", "human", "paused"):
            return f"source must be policy, human or paused, got {self.source!r}"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class ControlRequest(Message):
    """Asks the mapper to switch who is in control: takeover, handback, pause, resume or
    pause_toggle (a web page's button, a script). The answer is the next ControlSource."""

    SCHEMA = "control_request"
    VERSION = 1

    action: str
    device: str = ""
    """Who asks, as the arbiter notes it ("" : the sender's process name)."""


@register
@dataclasses.dataclass(kw_only=True)
class PolicyStep(Message):
    """One step of a policy input device: when its action was ready (stamp_ns), how old
    each input it used was when the step began (topic -> ms from that message's stamp),
    the inference time, and the action (the dataset's action names, in order)."""

    SCHEMA = "policy_step"
    VERSION = 1

    step: int
    inference_ms: float
    observation_age_ms: dict[str, float] = field(default_factory=dict)
    action: np.ndarray = field(default_factory=_empty)
    checkpoint: str = ""
    """The checkpoint folder the policy was loaded from."""
    weights_sha256: str = ""
    """The sha256 of its weights (model.safetensors)."""

    def check(self) -> str | None:
        if not all(isinstance(v, (int, float)) for v in self.observation_age_ms.values()):
            return "observation_age_ms must be numbers"
        return _numeric_1d(action=self.action)


@register
@dataclasses.dataclass(kw_only=True)
class SceneFrames(Message):
    """Where each body of the scene is, stamped like the robot state it goes with, so a
    3D view can show the robot move (the logger writes it as foxglove.FrameTransforms).
    poses: one row [x, y, z, qw, qx, qy, qz] per name, in the `parent` frame.
    """

    SCHEMA = "scene_frames"
    VERSION = 1

    parent: str = "world"
    names: list[str]
    poses: np.ndarray

    def check(self) -> str | None:
        if self.poses.dtype.kind not in "fiu" or self.poses.shape != (len(self.names), 7):
            return f"poses must be {len(self.names)} x 7 numbers, got {self.poses.shape}"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class LogEntry(Message):
    """One log line of a process (on log/<process>), so episodes keep the rig's logs.
    level is Python's: 10 debug, 20 info, 30 warning, 40 error, 50 critical.
    """

    SCHEMA = "log_entry"
    VERSION = 1

    level: int
    name: str
    message: str
    file: str = ""
    line: int = 0


@register
@dataclasses.dataclass(kw_only=True)
class CameraFrame(Message):
    """One JPEG frame. stamp_ns is the capture time (for sim: the sim state's stamp).

    intrinsics: [fx, fy, cx, cy] in pixels.
    """

    SCHEMA = "camera_frame"
    VERSION = 1

    camera: str
    width: int
    height: int
    jpeg: bytes
    intrinsics: np.ndarray
    frame_index: int = 0

    def check(self) -> str | None:
        if self.intrinsics.shape != (4,):
            return f"intrinsics must be [fx, fy, cx, cy], got shape {self.intrinsics.shape}"
        if self.width <= 0 or self.height <= 0:
            return f"bad size {self.width}x{self.height}"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class CameraHealth(Message):
    """Once a second per camera (on camera/<name>/health): is it streaming, how fast.

    state: streaming | connecting | reconnecting | ended. dropped: frames missing from
    the expected rate (gaps in capture) or never rendered (sim backlog).
    """

    SCHEMA = "camera_health"
    VERSION = 1

    camera: str
    source: str
    state: str
    rate_hz: float
    frames: int
    dropped: int
    reconnects: int = 0
    message: str = ""


@register
@dataclasses.dataclass(kw_only=True)
class EpisodeControl(Message):
    """A request to the logger (a query on episode/request), answered by one EpisodeReply.

    action: start | stop | discard | label | toggle (stop if recording, else start) |
    stop_if_recording (stop, and ok when nothing is recording). success labels the episode
    for stop and label; None leaves it unlabelled. request_id names the request: the
    logger answers a repeated id with the reply it gave, without acting again. The same
    message, action reset, asks the robot driver (robot/reset) for a new scene.
    """

    SCHEMA = "episode_control"
    VERSION = 3  # 2: request_id, toggle, stop_if_recording (reset on robot/reset); 3: seed
    ACTIONS = ("start", "stop", "discard", "label", "toggle", "stop_if_recording")

    action: str
    request_id: str
    task: str = ""
    success: bool | None = None
    seed: int | None = None
    """reset: the scene seed to set up (a recorded episode's, to replay it); None: a new
    random one."""


@register
@dataclasses.dataclass(kw_only=True)
class EpisodeStatus(Message):
    """The logger's answer to each control event, and a 1 Hz reminder of its state.

    state: idle | recording | saved | discarded | error.
    """

    SCHEMA = "episode_status"
    VERSION = 4  # 2: disk_free_bytes, disk_total_bytes; 3: saved_this_run; 4: labelled, succeeded

    state: str
    episode_index: int = -1
    path: str = ""
    task: str = ""
    duration_s: float = 0.0
    message: str = ""
    finalize_ms: float = 0.0
    disk_free_bytes: int = -1
    """Space left for the logger (not root) on the disk of its data folder; -1: unknown.
    The monitor warns before a full disk stops an episode."""
    disk_total_bytes: int = -1
    saved_this_run: int = 0
    """Episodes saved under this launch run: in every status, so a launcher on another
    machine counts them even if it missed a "saved" answer."""
    labelled_this_run: int = 0
    """Of those, the ones labelled success or failure (by the operator or the scene)."""
    succeeded_this_run: int = 0
    """Of those, the ones labelled success: the run's success ratio is this over labelled."""


@register
@dataclasses.dataclass(kw_only=True)
class MapperParams(Message):
    """Live tuning of the mapper (on mapper/params), and its answer (mapper/active_params).

    None leaves a value as it is. The logger records both, so every change is in the data.
    """

    SCHEMA = "mapper_params"
    VERSION = 1

    pos_scale: float | None = None
    rot_scale: float | None = None
    linear_max: float | None = None
    angular_max: float | None = None
    joint_scale: float | None = None


@register
@dataclasses.dataclass(kw_only=True)
class Heartbeat(Message):
    """Once a second from every process: is it alive, and is its loop keeping time."""

    SCHEMA = "heartbeat"
    VERSION = 3  # 3: missed_deadlines, lateness, gc

    process: str
    pid: int
    loop_hz: float
    missed_deadlines: int
    """Ticks of its fixed-rate loop begun over 10% of a period late, since it started."""
    jitter_ms: float
    cpu_percent: float
    rss_bytes: int
    invalid_messages: int = 0
    lateness_p50_ms: float = 0.0
    """How late its loop's recent ticks began against their absolute deadlines: p50, p99
    and max over the last few hundred ticks (0 for a process without a fixed-rate loop)."""
    lateness_p99_ms: float = 0.0
    lateness_max_ms: float = 0.0
    gc_collections: int = 0
    """Garbage collections in the last heartbeat interval, and the longest one's pause."""
    gc_pause_max_ms: float = 0.0
    realtime: bool = False
    """SCHED_FIFO is in force (launch.yaml's `realtime.priority`)."""
    scheduling: str = ""
    """What the process runs with: 'SCHED_FIFO 50, CPUs [0, 1]', 'normal nice 5, ...'."""
    scheduling_refused: str = ""
    """What of its `realtime:` the OS refused, and how to allow it; empty when none."""


@register
@dataclasses.dataclass(kw_only=True)
class ProcessLaunch(Message):
    """A launcher asks a machine's agent (on agent/<machine>/launch) to run one process.

    `module` names a teledemo process; `command` is an argv the agent's allow-list must hold
    exactly. `config_yaml` is the launcher's resolved launch.yaml, so the agent's machine
    needs no copy of it.
    """

    SCHEMA = "process_launch"
    VERSION = 1

    process: str
    module: str = ""
    command: list[str] = field(default_factory=list)
    restart: str = "on-failure"
    shutdown_on_exit: bool = False
    config_yaml: str = ""
    launcher: str = ""
    """The launcher's id: its processes stop when it has been gone for the agent's grace."""


@register
@dataclasses.dataclass(kw_only=True)
class ProcessStop(Message):
    """Stop one process an agent runs (on agent/<machine>/stop); the reply comes when done."""

    SCHEMA = "process_stop"
    VERSION = 1

    process: str
    timeout_s: float = 10.0


@register
@dataclasses.dataclass(kw_only=True)
class AgentReply(Message):
    """An agent's answer to a launch or stop: ok, or why it refused."""

    SCHEMA = "agent_reply"
    VERSION = 1

    ok: bool
    message: str = ""
    pid: int = 0
    returncode: int = 0


@register
@dataclasses.dataclass(kw_only=True)
class ProcessStatus(Message):
    """A supervised process changed state: starting | running | restarting | failed | stopped."""

    SCHEMA = "process_status"
    VERSION = 1

    machine: str
    process: str
    state: str
    pid: int = 0
    returncode: int | None = None
    restarts: int = 0
    message: str = ""


@register
@dataclasses.dataclass(kw_only=True)
class ProcessOutput(Message):
    """A batch of a supervised process's output lines, streamed back to the launcher."""

    SCHEMA = "process_output"
    VERSION = 1

    machine: str
    process: str
    lines: list[str] = field(default_factory=list)


@register
@dataclasses.dataclass(kw_only=True)
class EpisodeReply(Message):
    """The one answer to an EpisodeControl (from the logger) or to a reset (from the
    robot driver), sent to the asker only.

    result: ok | refused (the request was understood and not carried out: `reason` says
    why) | error (it failed: a write error, a full disk). reason is a code for programs:
    already_recording, not_recording, episode_limit, disk_full, write_error, estop,
    bad_request; message says it for people. state is the logger's after the request:
    idle | recording. scene_seed: the scene's new seed, for a reset.
    """

    SCHEMA = "episode_reply"
    VERSION = 1
    RESULTS = ("ok", "refused", "error")

    request_id: str
    action: str
    result: str
    reason: str = ""
    message: str = ""
    state: str = ""
    episode_index: int = -1
    path: str = ""
    scene_seed: int = -1

    @property
    def ok(self) -> bool:
        return self.result == "ok"

    def check(self) -> str | None:
        if self.result not in self.RESULTS:
            return f"result {self.result!r} is not one of {', '.join(self.RESULTS)}"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class ClockRequest(Message):
    """An agent asks the launcher's machine for its time (a query on clock/query): one
    NTP-style exchange, answered by one ClockReply."""

    SCHEMA = "clock_request"
    VERSION = 1

    machine: str
    """The asking machine."""
    sent_ns: int
    """When the asker sent it, by the asker's clock (NTP's t1)."""


@register
@dataclasses.dataclass(kw_only=True)
class ClockReply(Message):
    """The launcher's machine's answer to a ClockRequest, stamped by its clock."""

    SCHEMA = "clock_reply"
    VERSION = 1

    machine: str
    """The answering machine: the rig's reference clock."""
    request_sent_ns: int
    """The request's sent_ns, echoed (t1)."""
    received_ns: int
    """When the request arrived (t2)."""
    replied_ns: int
    """When this reply left (t3)."""


@register
@dataclasses.dataclass(kw_only=True)
class ClockOffset(Message):
    """How far a machine's clock is from the launcher's machine's (on clock/offset/<machine>),
    from the fastest exchange of a burst. A stamp taken on `machine` minus offset_ns is on
    the reference clock."""

    SCHEMA = "clock_offset"
    VERSION = 1

    machine: str
    reference: str
    """The machine whose clock it is measured against (the launcher's)."""
    offset_ns: int
    """This machine's clock minus the reference's (NTP's offset with the opposite sign:
    positive when this clock is ahead)."""
    uncertainty_ns: int
    """Half the round trip of the exchange used: the true offset is within this."""
    rtt_ns: int
    """That exchange's round trip, less the time the reference took to answer."""
    sample_time_ns: int
    """When that exchange was answered, on the reference clock."""
    samples: int = 0
    """Exchanges of the burst that were answered."""


@register
@dataclasses.dataclass(kw_only=True)
class PhoneSample(Message):
    """One message of a phone teleop page (on phone/sample), as the web process checked it:
    the page's own clock and sequence number, and stamp_ns, the page's event time moved onto
    the web machine's clock by the offset measured by ping (the receive time until one is
    measured). The `phone` input device turns these into InputState.

    stick: [x right, y up] in [-1, 1]; lift: up/down in [-1, 1]; orientation: the page's
    DeviceOrientation [alpha, beta, gamma] in degrees, empty without one; xr_pose: a WebXR
    viewer pose [x, y, z, qw, qx, qy, qz] in its `local` space (metres), empty without
    one; gripper: 0 open .. 1 closed."""

    SCHEMA = "phone_sample"
    VERSION = 1

    client: str
    """Which page (one id per open page), so two phones never mix their anchors."""
    page_seq: int
    page_stamp_ns: int
    """The page's clock (performance.timeOrigin + now()) when it sent this."""
    clock_offset_ns: int = 0
    """The page's clock minus the web machine's, from the fastest recent ping."""
    clock_rtt_ns: int = 0
    """That ping's round trip (0: no ping answered yet, stamp_ns is the receive time)."""
    received_ns: int = 0
    """When the web process read it off the page's socket: stamp_ns to here is the page
    and the network, here to the publish stamp the web process."""
    held: bool = False
    """The hold-to-move button: the dead-man switch and the clutch."""
    stick: list[float] = field(default_factory=lambda: [0.0, 0.0])
    lift: float = 0.0
    orientation: list[float] = field(default_factory=list)
    xr_pose: list[float] = field(default_factory=list)
    gripper: float = 0.0

    def check(self) -> str | None:
        values = [*self.stick, self.lift, *self.orientation, *self.xr_pose, self.gripper]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            return "stick, lift, orientation, xr_pose and gripper must be numbers"
        if len(self.stick) != 2:
            return f"stick must be [x, y], got {len(self.stick)} values"
        if len(self.orientation) not in (0, 3):
            return "orientation must be [alpha, beta, gamma] or empty"
        if len(self.xr_pose) not in (0, 7):
            return "xr_pose must be [x, y, z, qw, qx, qy, qz] or empty"
        return None


@register
@dataclasses.dataclass(kw_only=True)
class WebStatus(Message):
    """The web process's address and state (on web/status, once a second). It carries no
    token: whoever may connect reads it from `token_file` on the web machine."""

    SCHEMA = "web_status"
    VERSION = 1

    url: str
    """The console's address, without the token."""
    phone_url: str
    token_file: str
    listening: str
    """host:port the server is bound to (127.0.0.1 unless the LAN was asked for)."""
    cert_file: str
    cert_expires_ns: int
    """When the certificate in use lapses (a made one is renewed before)."""
    clients: int = 0
    """Open pages."""
    refused: int = 0
    """Requests and sockets refused: no token, a wrong one, or a foreign origin."""
    rate_limited: int = 0
    """Control messages dropped for coming faster than control_rate_hz."""
    invalid: int = 0
    """Messages from pages that were not valid (malformed JSON, a bad field): dropped."""
    phone_lost: int = 0
    """Phone messages missing from the pages' sequence numbers (lost on the way)."""
