"""The export itself: choose the episodes, read and plan them ahead, add them to a dataset
built in staging, and swap it in atomically; appending checks fps and features first."""

from __future__ import annotations

import argparse
import concurrent.futures
import copy
import ctypes
import dataclasses
import gc
import json
import os
import re
import shutil
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from teledemo.common import episode_file, lerobot_adapter, policy_features
from teledemo.tools.lib.export.frames import frames
from teledemo.tools.lib.export.layout import (
    INTERVENTION,
    Extras,
    Layout,
    declared_features,
    layout_for,
)
from teledemo.tools.lib.export.plan import Plan, plan_episode
from teledemo.tools.lib.export.streams import (
    BadEpisode,
    ExportError,
    Source,
    Streams,
    clock_notes,
    read_source,
    read_streams,
)

SIDECAR = Path("meta") / "teledemo_episodes.jsonl"


def parse_selection(text: str) -> set[int]:
    """'0-3,7' -> {0, 1, 2, 3, 7}."""
    out: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise ExportError(f"--episodes: {part!r} is not N or N-M")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        out.update(range(lo, hi + 1))
    return out


def _exchange(a: Path, b: Path) -> None:
    """Swap two directories atomically (Linux renameat2 RENAME_EXCHANGE)."""
    libc = ctypes.CDLL(None, use_errno=True)
    at_fdcwd, rename_exchange = -100, 2
    if libc.renameat2(at_fdcwd, bytes(a), at_fdcwd, bytes(b), rename_exchange) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"cannot swap {a} and {b}: {os.strerror(err)}")


def read_sidecar(root: Path) -> list[dict]:
    path = root / SIDECAR
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def check_compatible(existing: dict, features: dict, fps: int, ds_fps: int, out: Path) -> None:
    if ds_fps != fps:
        raise ExportError(f"{out}: the dataset is at {ds_fps} fps, this export at {fps} (--fps)")
    for key, ft in features.items():
        have = existing.get(key)
        if have is None:
            raise ExportError(f"{out}: the dataset has no feature {key!r}")
        for field in ("dtype", "shape", "names"):
            a, b = have.get(field), ft.get(field)
            if (list(a) if isinstance(a, (list, tuple)) else a) != (
                list(b) if isinstance(b, (list, tuple)) else b
            ):
                raise ExportError(f"{out}: feature {key!r} has {field} {a}, this export {b}")
    extra = {k for k in existing if k.startswith(("observation.", "action"))} - set(features)
    if extra:
        raise ExportError(f"{out}: the dataset has features this export lacks: {sorted(extra)}")


class Skips:
    """The episodes left out because they cannot be exported, and why. With --strict the
    first one ends the export instead."""

    def __init__(self, strict: bool):
        self.strict = strict
        self.items: list[tuple[Path, str]] = []

    def add(self, path: Path, exc: BadEpisode) -> None:
        reason = str(exc).removeprefix(f"{path}: ")
        if self.strict:
            raise ExportError(f"{path}: {reason} (--strict)") from exc
        self.items.append((path, reason))
        print(f"skipped {path.name}: {reason}", file=sys.stderr)

    def summary(self) -> str:
        lines = [f"skipped {len(self.items)} episode(s) that cannot be exported:"]
        lines += [f"  {path.name}: {reason}" for path, reason in self.items]
        return "\n".join(lines)


def select(
    args: argparse.Namespace, data_dir: Path, skips: Skips
) -> tuple[list[Source], list[str]]:
    files = episode_file.finished(data_dir)
    if not files:
        raise ExportError(f"{data_dir}: no episode_*.mcap files")
    chosen = parse_selection(args.episodes) if args.episodes else None
    sources, notes = [], []
    for path in files:
        name = episode_file.parse(path.name)
        if chosen is not None and name.index not in chosen:
            continue
        try:
            src = read_source(path)
        except BadEpisode as exc:
            skips.add(path, exc)
            continue
        if src.success is not True and not args.include_failed:
            notes.append(f"skipped {path.name}: success={src.meta.get('success', 'unknown')}")
            continue
        if src.flag_reasons:
            if args.skip_flagged:
                notes.append(f"skipped {path.name}: flagged ({'; '.join(src.flag_reasons)})")
                continue
            notes.append(f"warning: {path.name} is flagged: {'; '.join(src.flag_reasons)}")
        sources.append(src)
    for part in episode_file.unfinished(data_dir):
        notes.append(f"not exported: {part.name} is unfinished (`teledemo recover {part}`)")
    return sources, notes


def camera_fps(meta: dict[str, str]) -> int:
    try:
        sync = json.loads(meta.get("sync", "{}") or "{}")
    except json.JSONDecodeError:
        sync = {}
    rates = [
        v.get("expected_hz") or v.get("rate_hz") for k, v in sync.items() if k.startswith("camera/")
    ]
    rates = [r for r in rates if r]
    return int(round(min(rates))) if rates else 30


def policy_record(ready: Prepared) -> dict:
    """What the sidecar says of the policy in an episode: its checkpoint and the sha256 of
    its weights, the operator's takeovers, and the share of ticks a human was in control."""
    human = ready.plan.human
    takeovers = int(np.sum(human[1:] & ~human[:-1])) + int(bool(len(human)) and human[0])
    if not ready.streams.policy and not len(ready.streams.control_t):
        return {"policy": None, "interventions": 0, "human_share": 1.0}
    return {
        "policy": ready.streams.policy or None,
        "interventions": takeovers if ready.streams.policy else 0,
        "human_share": round(float(human.mean()), 4) if len(human) else 0.0,
    }


def chosen_cameras(args: argparse.Namespace) -> list[str] | None:
    """--cameras as names, [] for --no-images, None for every recorded camera."""
    if args.no_images:
        return []
    if args.cameras is None:
        return None
    return [c.strip() for c in args.cameras.split(",") if c.strip()]


def existing_features(out: Path) -> dict:
    return json.loads((out / "meta" / "info.json").read_text()).get("features", {})


def export_extras(
    args: argparse.Namespace, sources: list[Source] | None = None, appending: dict | None = None
) -> Extras:
    """--environment-state, --image-size and --intervention, checked; `intervention`
    None (auto): what the dataset appended to has (`appending`: its features), else on if
    any of `sources` recorded who was in control."""
    bodies = ()
    if args.environment_state is not None:
        bodies = tuple(b.strip() for b in args.environment_state.split(",") if b.strip())
        if not bodies:
            raise ExportError("--environment-state: no body named")
    size = None
    if args.image_size:
        try:
            size = policy_features.parse_image_size(args.image_size)
        except ValueError as exc:
            raise ExportError(f"--image-size: {exc}") from exc
    intervention = args.intervention
    if intervention is None and appending is not None:
        intervention = INTERVENTION in appending
    if intervention is None:
        intervention = any(s.recorded_control for s in sources or [])
    return Extras(environment_bodies=bodies, image_size=size, intervention=intervention)


@dataclasses.dataclass
class Prepared:
    """An episode read and planned, ready to be added."""

    src: Source
    streams: Streams
    layout: Layout
    plan: Plan


def prepare(
    src: Source, args: argparse.Namespace, fps: int, tolerance: float, extras: Extras
) -> Prepared:
    """Everything but the pixels; a BadEpisode if the episode cannot be exported."""
    streams = read_streams(
        src.path, args.clock_correct, cameras=chosen_cameras(args),
        scene=bool(extras.environment_bodies),
    )  # fmt: skip
    robot_type = src.meta.get("robot_type", "")
    declared = declared_features(robot_type) if robot_type else None
    layout = layout_for(streams, args.action, robot_type, declared, extras)
    plan = plan_episode(streams, layout, fps, tolerance, args.on_gap)
    if plan.gap_ticks and args.on_gap == "fail":
        raise ExportError(
            f"{src.path}: {plan.gap_ticks} ticks have no frame within {tolerance:.3f} s "
            "(--on-gap fail)"
        )
    return Prepared(src, streams, layout, plan)


def read_ahead(
    todo: list[Source],
    reader: concurrent.futures.Executor,
    args: argparse.Namespace,
    fps: int,
    tolerance: float,
    extras: Extras,
) -> Iterator[tuple[Source, concurrent.futures.Future]]:
    """Each episode with its prepare() running on `reader`: the first is submitted at once,
    each next one before this one is handed out, so the next episode is read while this one
    is encoded and the encoders do not wait for it between episodes."""
    first = reader.submit(prepare, todo[0], args, fps, tolerance, extras) if todo else None

    def items() -> Iterator[tuple[Source, concurrent.futures.Future]]:
        pending = first
        for i, src in enumerate(todo):
            current = pending
            if i + 1 < len(todo):
                pending = reader.submit(prepare, todo[i + 1], args, fps, tolerance, extras)
            yield src, current

    return items()


def export(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    data_dir, out = Path(args.data_dir), Path(args.out).resolve()
    if not data_dir.is_dir():
        raise ExportError(f"{data_dir}: no such folder")
    lerobot_adapter.dataset_class()  # a clear message now if lerobot is missing
    skips = Skips(args.strict)
    sources, notes = select(args, data_dir, skips)
    for note in notes:
        print(note, file=sys.stderr)
    if not sources:
        raise ExportError(
            f"{data_dir}: no episode selected ({len(notes) + len(skips.items)} skipped; "
            "unlabelled and failed episodes need --include-failed)"
        )
    fps = args.fps or camera_fps(sources[0].meta)
    tolerance = args.tolerance if args.tolerance is not None else 0.5 / fps
    existing = out.exists() and (out / "meta" / "info.json").exists()
    if out.exists() and not existing:
        raise ExportError(f"{out}: exists and is not a LeRobot dataset")
    done = {e["source_key"] for e in read_sidecar(out)} if existing else set()
    todo = [s for s in sources if s.key not in done]
    if not todo:
        print(f"nothing to export: {len(sources)} selected, all already in {out}")
        return 0
    extras = export_extras(args, todo, existing_features(out) if existing else None)
    for stale in out.parent.glob(f".{out.name}.staging-*"):
        shutil.rmtree(stale, ignore_errors=True)  # left by an export that was killed
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    out.parent.mkdir(parents=True, exist_ok=True)
    previous_sigterm = signal.signal(signal.SIGTERM, signal.default_int_handler)
    records: list[dict] = []
    ds = layout = first = None
    start_index = 0
    try:
        with (
            concurrent.futures.ThreadPoolExecutor(max(1, args.workers)) as pool,
            concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="prepare") as reader,
        ):
            for robot_type in sorted({s.meta.get("robot_type", "") for s in todo} - {""}):
                declared_features(robot_type)  # LeRobot's robot imports, here and not on reader
            gc.freeze()  # what the imports made lives to the end: no collection walks it again
            ahead = read_ahead(todo, reader, args, fps, tolerance, extras)
            for src, pending in tqdm(
                ahead, total=len(todo), desc="episodes", unit="ep", disable=None
            ):
                try:
                    ready = pending.result()
                    if layout is not None and ready.layout.features != layout.features:
                        raise BadEpisode(f"its features differ from {first.name}'s")
                    if layout is not None and ready.layout.joint_units != layout.joint_units:
                        raise BadEpisode(
                            f"its joint units {list(ready.layout.joint_units)} differ from "
                            f"{first.name}'s {list(layout.joint_units)}"
                        )
                except BadEpisode as exc:
                    skips.add(src.path, exc)
                    continue
                if ds is None:  # the first episode that can be exported sets the features
                    layout, first = ready.layout, src.path
                    ds, start_index = open_dataset(args, out, staging, existing, layout, fps, src)
                try:
                    add_episode(ds, ready, args, pool)
                except BadEpisode as exc:
                    ds.clear_episode_buffer()
                    skips.add(src.path, exc)
                    continue
                ds.save_episode()
                plan = ready.plan
                record = {
                    "episode_index": start_index + len(records),
                    "source": str(src.path.resolve()),
                    "source_key": src.key,
                    "success": src.success,
                    "task": args.task or src.meta.get("task") or "unknown task",
                    "frames": len(plan.ticks),
                    "grid_ticks": plan.total_ticks,
                    "gap_ticks": plan.gap_ticks,
                    "on_gap": args.on_gap,
                    "max_frame_offset_ms": round(plan.max_frame_offset_ms, 3),
                    "first_tick_ns": plan.first_tick_ns,
                    "clock_correction": ready.streams.corrections,
                    "flag_reasons": src.flag_reasons,
                    "action": layout.action_kind,
                    "joint_units": list(layout.joint_units),
                    "environment_bodies": list(layout.environment_bodies),
                    **policy_record(ready),
                    "image_size": list(layout.image_size) if layout.image_size else None,
                    "recovered": src.meta.get("recovered") == "true",
                }
                records.append(record)
                for line in clock_notes(ready.streams, args.clock_correct):
                    tqdm.write(f"{src.path.name}: {line}", file=sys.stderr)
                tqdm.write(
                    f"{src.path.name} -> episode {record['episode_index']}: {record['frames']} frames, "
                    f"{plan.gap_ticks} of {plan.total_ticks} ticks with a camera gap ({args.on_gap})",
                    file=sys.stderr,
                )
        if ds is None:
            raise ExportError(f"{data_dir}: no episode could be exported\n{skips.summary()}")
        ds.finalize()
        short = lerobot_adapter.short_videos(args.repo_id, staging, fps, start_index)
        if short:
            raise ExportError(
                "LeRobot's video encoder dropped frames, the dataset in --out is as it was "
                "before; export again on a less busy machine:\n  " + "\n  ".join(short)
            )
        with open(staging / SIDECAR, "a") as f:
            for record in records:
                f.write(json.dumps(record) + "\n")
        if existing:
            _exchange(staging, out)
            shutil.rmtree(staging)  # now the previous dataset
        else:
            os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous_sigterm)
    print(
        f"exported {len(records)} episode(s), {sum(r['frames'] for r in records)} frames at {fps} fps "
        f"into {out} (lerobot {lerobot_adapter.version()}, action: {layout.action_kind})"
    )
    if skips.items:
        print(skips.summary())
    return 0


def open_dataset(
    args: argparse.Namespace,
    out: Path,
    staging: Path,
    existing: bool,
    layout: Layout,
    fps: int,
    first: Source,
) -> tuple[object, int]:
    """The dataset in staging, new or a copy of the one in `out`; and its next episode
    index."""
    if existing:
        shutil.copytree(out, staging, symlinks=True)
        ds = lerobot_adapter.open_for_append(args.repo_id, staging, args.codec)
        check_compatible(ds.meta.features, layout.features, fps, int(ds.meta.fps), out)
        kinds = {e.get("action") for e in read_sidecar(out)} - {None, layout.action_kind}
        if kinds:  # same names, other units (joint targets against joint velocities)
            raise ExportError(
                f"{out}: the dataset's action is {', '.join(sorted(kinds))}, this export's "
                f"{layout.action_kind} (--action)"
            )
        units = {tuple(e["joint_units"]) for e in read_sidecar(out) if "joint_units" in e}
        if units - {layout.joint_units}:  # same names, other units (degrees against -100..100)
            raise ExportError(
                f"{out}: the dataset's joint units are {list(units.pop())}, this export's "
                f"{list(layout.joint_units)}"
            )
        return ds, ds.meta.total_episodes
    features = copy.deepcopy(layout.features)  # LeRobot adds to the dict it is given
    robot_type = first.meta.get("robot_type", "unknown")
    return lerobot_adapter.create(args.repo_id, staging, fps, features, robot_type, args.codec), 0


def add_episode(
    ds: object, ready: Prepared, args: argparse.Namespace, pool: concurrent.futures.Executor
) -> None:
    """Add every kept tick of one episode to the dataset's episode buffer."""
    from tqdm import tqdm

    src, plan = ready.src, ready.plan
    task = args.task or src.meta.get("task") or "unknown task"
    bar = tqdm(total=len(plan.ticks), desc=src.path.name, unit="frame", leave=False, disable=None)
    try:
        images_of_ticks = frames(src.path, ready.streams, plan, pool, ready.layout.image_size)
        for k, images in enumerate(images_of_ticks):
            frame = {"observation.state": plan.state[k], "action": plan.action[k], "task": task}
            if plan.ee_pose is not None:
                frame["observation.ee_pose"] = plan.ee_pose[k]
            if plan.environment_state is not None:
                frame[policy_features.ENVIRONMENT_STATE] = plan.environment_state[k]
            if ready.layout.intervention:
                frame[INTERVENTION] = np.array([plan.human[k]], dtype=bool)
            for name, image in images.items():
                frame[f"observation.images.{name}"] = image
            ds.add_frame(frame)
            bar.update()
    finally:
        bar.close()
