"""Topic names, relative to the rig prefix (the full key is `<prefix>/<topic>`)."""

ROBOT_COMMAND = "robot/command"
ROBOT_STATE = "robot/state"
ROBOT_STATUS = "robot/status"
ROBOT_ESTOP = "robot/estop"
SIM_STATE = "sim/state"
SCENE_FRAMES = "scene/frames"
EPISODE_CONTROL = "episode/control"
EPISODE_STATUS = "episode/status"
MAPPER_PARAMS = "mapper/params"
MAPPER_ACTIVE_PARAMS = "mapper/active_params"


def input_topic(device: str) -> str:
    return f"input/{device}"


def camera_topic(camera: str) -> str:
    return f"camera/{camera}"


def camera_health_topic(camera: str) -> str:
    return f"camera/{camera}/health"


def heartbeat_topic(process: str) -> str:
    return f"heartbeat/{process}"


def log_topic(process: str) -> str:
    return f"log/{process}"


def alive_topic(machine: str, process: str) -> str:
    """Liveliness token of a running process (held for as long as its session lives)."""
    return f"alive/{machine}/{process}"


ALIVE_ALL = "alive/**"
