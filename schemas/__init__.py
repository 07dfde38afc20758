"""Message schemas and topic names: the one place every message type is defined."""

from teledemo.schemas import topics
from teledemo.schemas.messages import (
    AgentReply,
    CameraFrame,
    CameraHealth,
    ClockOffset,
    ClockReply,
    ClockRequest,
    EpisodeControl,
    EpisodeReply,
    EpisodeStatus,
    EStop,
    Heartbeat,
    InputState,
    LogEntry,
    MapperParams,
    ProcessLaunch,
    ProcessOutput,
    ProcessStatus,
    ProcessStop,
    RobotCommand,
    RobotState,
    RobotStatus,
    SceneFrames,
    SimState,
)

SCHEMA_VERSION = 8
"""The version of the whole message set, recorded in episode metadata."""

__all__ = [
    "SCHEMA_VERSION",
    "AgentReply",
    "CameraFrame",
    "CameraHealth",
    "ClockOffset",
    "ClockReply",
    "ClockRequest",
    "EpisodeControl",
    "EpisodeReply",
    "EStop",
    "EpisodeStatus",
    "Heartbeat",
    "InputState",
    "LogEntry",
    "MapperParams",
    "ProcessLaunch",
    "ProcessOutput",
    "ProcessStatus",
    "ProcessStop",
    "RobotCommand",
    "RobotState",
    "RobotStatus",
    "SceneFrames",
    "SimState",
    "topics",
]
