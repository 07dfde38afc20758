"""teledemo inspect: review an episode, or summarize a data folder ("every 50 episodes,
spot-check a few").

- `inspect EPISODE.mcap` prints its topics, counts, rates, camera gaps, metadata, sync
  report and each machine's clock offset to the launcher's. With `--report [PNG]` it also draws its PNG report (beside it by default): the
  state, command and input trajectories with the episode's events marked, a contact
  sheet of every camera at evenly spaced times, and the sync figures.
- `inspect DATA_DIR` prints the dataset: episodes per task, success ratio, total
  duration, and the episodes the sync report flagged, with why.
`--json` gives the same as JSON for both. Only `--report` and `--contact-sheet` write files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from teledemo.common import episode_file
from teledemo.common.episode_file import EpisodeFile, EpisodeFileError
from teledemo.tools.lib.episode_report import sync_lines


def summarize(path: Path) -> dict:
    """Facts about one finished episode file."""
    times: dict[str, list[int]] = {}
    first = last = None
    with EpisodeFile(path) as ep:
        for _schema, channel, message in ep.messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.publish_time)
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
        metadata = ep.metadata
        image_topics = ep.camera_topics
    duration = (last - first) / 1e9 if first is not None else 0.0
    topics = {}
    for topic in sorted(times):
        stamps = sorted(times[topic])
        span = (stamps[-1] - stamps[0]) / 1e9 if len(stamps) > 1 else 0.0
        entry = {
            "count": len(stamps),
            "rate_hz": round((len(stamps) - 1) / span, 3) if span > 0 else 0.0,
        }
        if topic in image_topics:
            gaps = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:], strict=False)]
            entry["max_gap_s"] = round(max(gaps), 6) if gaps else 0.0
        topics[topic] = entry
    episode = metadata.get("episode", {})
    for key in ("message_counts", "dropped", "cameras", "sync", "clock", "flag_reasons"):
        if key in episode:
            try:
                episode[key] = json.loads(episode[key])
            except json.JSONDecodeError:
                pass
    return {
        "path": str(path),
        "duration_s": round(duration, 3),
        "message_count": sum(t["count"] for t in topics.values()),
        "topics": topics,
        "cameras": image_topics,
        "metadata": metadata,
    }


def episode_files(path: Path) -> list[Path]:
    if path.is_dir():
        return episode_file.finished(path)
    if path.is_file():
        return [path]
    raise EpisodeFileError(f"{path}: no such file or folder")


def clock_lines(clock: dict) -> list[str]:
    """Each machine's clock against the launcher's, as its agent measured it."""
    return [
        f"clock: {machine} {c['offset_ms']:+.3f} ms from {c['reference'] or 'the launcher'}'s "
        f"(±{c['uncertainty_ms']:.3f} ms; range {c['offset_min_ms']:+.3f} .. "
        f"{c['offset_max_ms']:+.3f}, drift {c['drift_ms']:+.3f} ms; {c['samples']} samples)"
        for machine, c in sorted(clock.items())
    ]


def format_text(info: dict) -> str:
    meta = info["metadata"].get("episode", {})
    lines = [
        f"{info['path']}",
        f"  episode {meta.get('index', '?')}  task: {meta.get('task', '')!r}  "
        f"success: {meta.get('success', 'unknown')}  duration: {info['duration_s']:.2f} s  "
        f"messages: {info['message_count']}",
        f"  {'topic':<28}{'count':>8}{'rate Hz':>10}{'max gap s':>11}",
    ]
    for topic, t in info["topics"].items():
        gap = f"{t['max_gap_s']:>11.3f}" if "max_gap_s" in t else ""
        lines.append(f"  {topic:<28}{t['count']:>8}{t['rate_hz']:>10.2f}{gap}")
    sync = meta.get("sync")
    if isinstance(sync, dict) and sync:
        lines += [f"  {line}" for line in sync_lines(sync)]
    clock = meta.get("clock")
    if isinstance(clock, dict):
        lines += [f"  {line}" for line in clock_lines(clock)]
    for reason in meta.get("flag_reasons") or []:
        lines.append(f"  FLAGGED: {reason}")
    for key, value in meta.items():
        if key not in ("index", "task", "success", "sync", "clock", "flag_reasons"):
            text = json.dumps(value) if isinstance(value, (dict, list)) else value
            lines.append(f"  {key}: {text}")
    return "\n".join(lines)


def dataset_summary(infos: list[dict]) -> dict:
    """Episodes per task, success ratio, total duration and flagged episodes."""
    tasks: dict[str, dict] = {}
    flagged = []
    for info in infos:
        meta = info["metadata"].get("episode", {})
        task = tasks.setdefault(
            meta.get("task", ""), {"episodes": 0, "success": 0, "failure": 0, "unknown": 0}
        )
        task["episodes"] += 1
        outcome = {"true": "success", "false": "failure"}.get(meta.get("success"), "unknown")
        task[outcome] += 1
        if meta.get("flagged") == "true":
            flagged.append({"path": info["path"], "reasons": meta.get("flag_reasons") or []})
    labelled = sum(t["success"] + t["failure"] for t in tasks.values())
    successes = sum(t["success"] for t in tasks.values())
    return {
        "episodes": len(infos),
        "total_duration_s": round(sum(i["duration_s"] for i in infos), 3),
        "success_ratio": round(successes / labelled, 4) if labelled else None,
        "tasks": tasks,
        "flagged": flagged,
    }


def format_summary(summary: dict, infos: list[dict], unfinished: list[Path]) -> str:
    ratio = summary["success_ratio"]
    lines = [
        f"{summary['episodes']} episodes, {summary['total_duration_s'] / 60:.1f} min, "
        f"success ratio {'-' if ratio is None else f'{ratio:.0%}'} (of labelled episodes)",
        f"  {'task':<36}{'episodes':>9}{'success':>9}{'failure':>9}{'unknown':>9}",
    ]
    for task, t in sorted(summary["tasks"].items()):
        lines.append(
            f"  {task[:35]:<36}{t['episodes']:>9}{t['success']:>9}{t['failure']:>9}"
            f"{t['unknown']:>9}"
        )
    lines.append(f"  {'episode':<24}{'task':<28}{'success':>8}{'duration s':>12}  flagged")
    for info in infos:
        meta = info["metadata"].get("episode", {})
        flag = "yes" if meta.get("flagged") == "true" else ""
        lines.append(
            f"  {Path(info['path']).name:<24}{meta.get('task', '')[:27]:<28}"
            f"{meta.get('success', '?'):>8}{info['duration_s']:>12.2f}  {flag}"
        )
    for item in summary["flagged"]:
        lines.append(f"  flagged {Path(item['path']).name}: {'; '.join(item['reasons'])}")
    for p in unfinished:
        lines.append(f"  unfinished {p.name}: run `teledemo recover {p}`")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="an episode .mcap file, or a data folder of episodes")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    parser.add_argument(
        "--report",
        metavar="PNG",
        nargs="?",
        const="",
        help="for one episode: also draw its PNG report, into PNG "
        "(default: beside it, episode_NNNNNN.report.png)",
    )
    parser.add_argument(
        "--contact-sheet",
        metavar="OUT",
        help="also draw frames of every camera: OUT is a .png for one episode file, "
        "or a folder that gets one episode_NNNNNN.png per episode",
    )


def run(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if args.report is not None and not path.is_file():
        print("error: --report draws one episode: give an episode file", file=sys.stderr)
        return 2
    try:
        files = episode_files(path)
        if path.is_file():
            infos = [summarize(path)]
    except EpisodeFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if not files:
        print(f"error: {args.path}: no episode_*.mcap files", file=sys.stderr)
        return 1
    unreadable: list[EpisodeFileError] = []
    if path.is_file():
        print(json.dumps(infos[0], indent=2) if args.json else format_text(infos[0]))
    else:  # one bad file does not hide the others
        infos = []
        for f in files:
            try:
                infos.append(summarize(f))
            except EpisodeFileError as exc:
                unreadable.append(exc)
        summary = dataset_summary(infos)
        if args.json:
            problems = [str(exc) for exc in unreadable]
            print(json.dumps({"summary": summary, "episodes": infos, "unreadable": problems},
                             indent=2))  # fmt: skip
        else:
            print(format_summary(summary, infos, episode_file.unfinished(path)))
            for exc in unreadable:
                print(f"  unreadable: {exc}")
    try:
        if args.report is not None or args.contact_sheet:
            from teledemo.tools.lib import episode_report
        if args.report is not None:
            out = Path(args.report) if args.report else path.with_suffix(".report.png")
            print(f"report: {episode_report.write_report(path, out)}", file=sys.stderr)
        if args.contact_sheet:
            out = Path(args.contact_sheet)
            for f in [Path(info["path"]) for info in infos]:
                target = out if path.is_file() else out / f"{f.name.split('.')[0]}.png"
                sheet = episode_report.write_contact_sheet(f, target)
                print(f"contact sheet: {sheet}", file=sys.stderr)
    except EpisodeFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 1 if unreadable else 0
