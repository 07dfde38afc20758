"""Topic names, relative to the rig prefix (the full key is `<prefix>/<topic>`)."""

ROBOT_COMMAND = "robot/command"
ROBOT_STATE = "robot/state"
ROBOT_STATUS = "robot/status"
ROBOT_ESTOP = "robot/estop"
SIM_STATE = "sim/state"
SCENE_FRAMES = "scene/frames"
EPISODE_REQUEST = "episode/request"
"""The logger's queryable: an EpisodeControl in, one EpisodeReply back to the asker."""
EPISODE_REPLY = "episode/reply"
"""Where the logger records its replies in the episode (replies go to the asker only)."""
ROBOT_RESET = "robot/reset"
"""The robot driver's queryable: new scene, answered with an EpisodeReply and its seed."""
EPISODE_STATUS = "episode/status"
CONTROL_TOPICS = (ROBOT_COMMAND, ROBOT_ESTOP, ROBOT_STATE, "input/", "phone/")
"""The control path's topics (a trailing slash: every topic under it). The bus sends them
at a higher Zenoh priority than everything else, so no burst of camera frames on a shared
link (a router's, a bridge's) queues ahead of a command."""
MAPPER_PARAMS = "mapper/params"
MAPPER_ACTIVE_PARAMS = "mapper/active_params"
CLOCK_QUERY = "clock/query"
"""The launcher's queryable: a ClockRequest in, a ClockReply stamped by its clock back."""
CLOCK_OFFSET_ALL = "clock/offset/*"
PHONE_SAMPLE = "phone/sample"
"""What phone teleop pages send, checked by the web process; the `phone` input reads it."""
WEB_STATUS = "web/status"
POLICY_STEP = "policy/step"
CONTROL_SOURCE = "control/source"
CONTROL_REQUEST = "control/request"
"""Take over, hand back, pause, resume: to the mapper, which answers on control/source."""
"""Who is in control (policy, human, paused): the mapper decides, with every command."""
"""Each step of a policy input device: its observation ages and inference time."""


def is_control(topic: str) -> bool:
    return any(topic.startswith(t) if t.endswith("/") else topic == t for t in CONTROL_TOPICS)


def input_topic(device: str) -> str:
    return f"input/{device}"


def camera_topic(camera: str) -> str:
    return f"camera/{camera}"


def camera_health_topic(camera: str) -> str:
    return f"camera/{camera}/health"


def clock_offset_topic(machine: str) -> str:
    """Where an agent publishes its machine's ClockOffset to the launcher's clock."""
    return f"clock/offset/{machine}"


def heartbeat_topic(process: str) -> str:
    return f"heartbeat/{process}"


def log_topic(process: str) -> str:
    return f"log/{process}"


def alive_topic(machine: str, process: str) -> str:
    """Liveliness token of a running process (held for as long as its session lives)."""
    return f"alive/{machine}/{process}"


def parse_alive(topic: str) -> tuple[str, str] | None:
    """(machine, process) of an alive_topic(), or None for anything else."""
    parts = topic.split("/")
    return (parts[1], parts[2]) if len(parts) == 3 and parts[0] == "alive" else None


ALIVE_ALL = "alive/**"
AGENT = "agent"
"""The process name an agent's liveliness token carries: alive/<machine>/agent."""


def agent_topic(machine: str, what: str) -> str:
    """An agent's keys: launch and stop (queryables), status and output (published)."""
    return f"agent/{machine}/{what}"


AGENT_STATUS_ALL = "agent/*/status"
AGENT_OUTPUT_ALL = "agent/*/output"


def launcher_topic(launcher_id: str) -> str:
    """Liveliness token of a running launcher; its agents' processes outlive it briefly."""
    return f"launcher/{launcher_id}"


def describe_launcher(launcher_id: str) -> str:
    """A launcher id (`<machine>-<pid>-<hex>`, tools/launch.py: new_launch_id) as a person
    finds that launcher: "launcher on machine 'vm' (pid 1234)"."""
    parts = launcher_id.rsplit("-", 2)
    if len(parts) == 3 and parts[1].isdigit():
        return f"launcher on machine {parts[0]!r} (pid {parts[1]})"
    return f"launcher {launcher_id!r}"
