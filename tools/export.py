"""teledemo export lerobot: turn recorded MCAP episodes into a LeRobot dataset.

Each episode is resampled onto the dataset's fps grid (tools/lib/resample.py): at each tick the
frame each camera really captured nearest to it, the robot state interpolated at it, and
the command in force at it. The dataset is built in a staging folder next to --out and
swapped in atomically when it is complete, so an interrupted export (Ctrl-C, SIGKILL)
leaves the previous dataset as it was. Exporting into an existing dataset appends only
the episodes it does not have yet (matched by episode index and start time), after
checking that fps and features match.

Features:
- observation.images.<camera>: video of the source frames (decoded from the MCAP JPEGs);
- observation.state: joint positions and gripper (mobile bases: base x, y, yaw, v, w),
  named after the robot's joints;
- observation.ee_pose: end-effector [x, y, z, qw, qx, qy, qz] (arms);
- action: the command in the robot's action space, named. Cartesian rigs: the joint target
  the driver servoed to (`--action joint-target`, the default), the end-effector move per
  dataset frame and gripper (`--action delta`), or the end-effector velocity and gripper
  (`--action ee-velocity`).
A robot LeRobot knows (the episode's robot_type is a LeRobot type, e.g. so101_follower)
gets the features lerobot-record would write for it instead: observation.state and action
exactly as LeRobot declares them (`hw_to_dataset_features` of the robot's
observation_features and action_features: for the SO-101, float32 (6,) named
shoulder_pan.pos ... gripper.pos), the state being the joint positions the driver read and
the action the goal it wrote (RobotState.joint_target), so a policy sees the same columns
in either dataset; no ee_pose.
Recordings of both command forms are read: velocities (RobotCommand v3, message set 4 and
later) and per-control-tick deltas (ee_delta, joint_delta: message set 3 and before), which
are turned into velocities with the recording's control rate (one robot state per tick), so
an action means the same whichever rig recorded it. `--action delta` is velocity x 1 / fps.
The task comes from each episode's metadata; the success label, the source MCAP file and
the resampling figures of every episode are in meta/teledemo_episodes.jsonl.

Stamps taken on another machine are put on the launcher's clock with the offsets its
agent measured and the logger recorded (clock/offset/<machine>; each channel's metadata
names its machine), when the episode has any (`--clock-correct`, the default then;
`--no-clock-correct` keeps the stamps as recorded). What was corrected, by how much, is
printed and kept in the sidecar.

A recovered episode exports like any other: each camera's size is read from its frames. An
episode that cannot be exported (unreadable, no metadata, truncated, no state, commands
or frames) is skipped, and the summary names it and why; with --strict it fails the
export instead, leaving --out as it was."""

from __future__ import annotations

import argparse
import os
import sys

from teledemo.common import lerobot_adapter, policy_features
from teledemo.tools.lib.export.layout import ARM_ACTION_KINDS
from teledemo.tools.lib.export.streams import ExportError
from teledemo.tools.lib.export.write import export


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    p = sub.add_parser(
        "lerobot", help="a LeRobot dataset (videos, parquet), checked by LeRobot's loader"
    )
    p.add_argument("data_dir", help="folder of recorded episode_*.mcap files")
    p.add_argument("--out", required=True, help="dataset folder (created, or appended to)")
    p.add_argument("--repo-id", required=True, help="dataset name, e.g. me/pick_cube")
    p.add_argument("--fps", type=int, help="grid rate (default: the cameras' rate)")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--success-only", action="store_true", help="only successes (default: skip failures)"
    )
    which.add_argument(
        "--include-failed", action="store_true", help="keep failed episodes, with the label"
    )
    p.add_argument(
        "--skip-flagged", action="store_true", help="skip episodes the sync report flagged"
    )
    p.add_argument("--task", help="task string for every episode (default: each episode's own)")
    p.add_argument("--episodes", metavar="SEL", help="episode indices, e.g. 0-9,12 (default: all)")
    p.add_argument(
        "--codec",
        choices=["libsvtav1", "h264"],
        default="libsvtav1",
        help="video codec (default libsvtav1)",
    )
    p.add_argument(
        "--action", choices=["auto", *ARM_ACTION_KINDS], default="auto",
        help="Cartesian rigs: joint-target (default), delta (dx..dyaw per frame, gripper) "
        "or ee-velocity (vx..wz, gripper)",
    )  # fmt: skip
    p.add_argument(
        "--on-gap", choices=["drop", "hold", "fail"], default="drop",
        help="a tick whose nearest frame of some camera is further than --tolerance: leave it "
        "out (default), repeat the last frame, or stop",
    )  # fmt: skip
    p.add_argument("--tolerance", type=float, help="seconds (default: half a frame period)")
    p.add_argument(
        "--clock-correct", action=argparse.BooleanOptionalAction, default=None,
        help="put stamps taken on other machines on the launcher's clock with the offsets "
        "their agents measured (default: on when the episode recorded any)",
    )  # fmt: skip
    p.add_argument(
        "--environment-state", nargs="?", const=",".join(policy_features.TASK_BODIES),
        metavar="BODIES",
        help="add observation.environment_state: the recorded scene poses (/tf) of these "
        f"bodies, x y z qw qx qy qz each (default: {','.join(policy_features.TASK_BODIES)}, "
        "the sim task's); sim episodes only",
    )  # fmt: skip
    images = p.add_mutually_exclusive_group()
    images.add_argument(
        "--cameras", metavar="NAMES", help="cameras to export, e.g. front,wrist (default: all)"
    )
    images.add_argument(
        "--no-images", action="store_true", help="export no camera (state and action only)"
    )
    p.add_argument(
        "--image-size",
        metavar="WxH",
        help="resize every video, e.g. 160x120 (default: as recorded)",
    )
    p.add_argument(
        "--intervention", action=argparse.BooleanOptionalAction, default=None,
        help="add `intervention` (bool, True on the ticks a human was in control), as "
        "lerobot-rollout's DAgger writes it (default: on when an episode ran a policy)",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="JPEG decode threads")
    p.add_argument(
        "--strict", action="store_true",
        help="fail on the first episode that cannot be exported (default: skip it, say why)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    try:
        return export(args)
    except (ExportError, lerobot_adapter.LeRobotMissing) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: the dataset in --out is as it was before", file=sys.stderr)
        return 130
