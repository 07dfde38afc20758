"""What `teledemo eval` reports of its trials, with no rig: the success rate with its
95% Wilson interval, times to success, interventions, observation ages and missed
deadlines, one line per trial, and a contact sheet of each trial's last frame."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

Z95 = 1.959964
"""The normal quantile of a two-sided 95% interval."""


@dataclasses.dataclass
class Trial:
    """One seeded attempt, from its episode start to success or the timeout."""

    seed: int
    success: bool
    duration_s: float
    time_to_success_s: float | None = None
    interventions: int = 0
    """Times control went to the human during the trial (control/source)."""
    human_share: float = 0.0
    """Share of the trial's control/source ticks that were the human's."""
    episode: str = ""
    """The recorded episode's file (with --record)."""
    missed_deadlines: int = 0
    ticks: int = 0
    """Robot states received during the trial, and the driver's missed deadlines in it."""


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion: sound at 0 and n successes
    and for few trials, where the normal approximation gives bounds outside [0, 1]."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def percentiles(values: list[float], qs: tuple[int, ...]) -> dict[str, float | None]:
    """{"p50": ..., "p90": ...}: None for each when there are no values."""
    if not values:
        return {f"p{q}": None for q in qs}
    return {f"p{q}": float(np.percentile(values, q)) for q in qs}


def summarize(
    operator: str,
    trials: list[Trial],
    observation_ages_ms: dict[str, list[float]] | None = None,
) -> dict:
    """One row of the report: the operator's trials and what they add up to."""
    wins = sum(t.success for t in trials)
    low, high = wilson_interval(wins, len(trials))
    ticks = sum(t.ticks for t in trials)
    missed = sum(t.missed_deadlines for t in trials)
    return {
        "operator": operator,
        "trials": len(trials),
        "successes": wins,
        "success_rate": wins / len(trials) if trials else None,
        "wilson95": [low, high],
        "time_to_success_s": percentiles(
            [t.time_to_success_s for t in trials if t.time_to_success_s is not None], (50, 90)
        ),
        "interventions": sum(t.interventions for t in trials),
        "human_share": float(np.mean([t.human_share for t in trials])) if trials else 0.0,
        "observation_age_ms": {
            topic: percentiles(ages, (50, 99))
            for topic, ages in sorted((observation_ages_ms or {}).items())
        },
        "missed_deadlines": missed,
        "ticks": ticks,
        "per_trial": [dataclasses.asdict(t) for t in trials],
    }


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _s(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} s"


def trial_line(index: int, trial: Trial) -> str:
    """One trial, as it ends."""
    result = "success" if trial.success else "failure"
    when = f"in {trial.time_to_success_s:.1f} s" if trial.time_to_success_s is not None else ""
    line = f"  trial {index:>3}  seed {trial.seed:<6} {result:<8} {when:<10}"
    if trial.interventions:
        line += f" {trial.interventions} intervention(s), {trial.human_share:.0%} human"
    return line.rstrip()


def row_lines(row: dict) -> list[str]:
    """The summary of one row, for people."""
    if not row["trials"]:
        return [f"{row['operator']}: no trials ran"]
    low, high = row["wilson95"]
    times = row["time_to_success_s"]
    lines = [
        f"{row['operator']}: success {row['successes']}/{row['trials']} = "
        f"{row['success_rate']:.2f} (95% Wilson interval {low:.2f}-{high:.2f}); "
        f"time to success p50 {_s(times['p50'])}, p90 {_s(times['p90'])}",
        f"  interventions {row['interventions']} (human share {row['human_share']:.0%}); "
        f"driver missed deadlines {row['missed_deadlines']} of {row['ticks']} ticks",
    ]
    for topic, age in row["observation_age_ms"].items():
        lines.append(
            f"  observation age {topic}: p50 {_ms(age['p50'])} ms, p99 {_ms(age['p99'])} ms"
        )
    if row.get("contact_sheet"):
        lines.append(f"  contact sheet: {row['contact_sheet']}")
    return lines


def contact_sheet(
    frames: list[np.ndarray | None], trials: list[Trial], path: Path, columns: int = 5
) -> Path:
    """A PNG grid of each trial's last frame (RGB), framed green for a success and red
    for a failure, captioned with the seed and the time to success."""
    import cv2

    cell_w, cell_h, caption = 256, 192, 24
    columns = max(1, min(columns, len(trials)))
    rows = max(1, math.ceil(len(trials) / columns))
    sheet = np.full((rows * (cell_h + caption), columns * cell_w, 3), 255, np.uint8)
    for i, (frame, trial) in enumerate(zip(frames, trials, strict=True)):
        y, x = (i // columns) * (cell_h + caption), (i % columns) * cell_w
        if frame is None:
            cell = np.full((cell_h, cell_w, 3), 200, np.uint8)
        else:
            cell = cv2.resize(frame, (cell_w, cell_h), interpolation=cv2.INTER_AREA)
        colour = (40, 160, 40) if trial.success else (200, 40, 40)
        cv2.rectangle(cell, (0, 0), (cell_w - 1, cell_h - 1), colour, 4)
        sheet[y : y + cell_h, x : x + cell_w] = cell
        result = f"{trial.time_to_success_s:.1f} s" if trial.success else "failed"
        text = f"seed {trial.seed}: {result}"
        origin = (x + 6, y + cell_h + 17)
        cv2.putText(sheet, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the contact sheet")
    return path
