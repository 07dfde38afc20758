"""The eval report's figures, with no rig: the Wilson interval against its known values,
the summary of trials, the per-trial line and the contact sheet's picture."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from teledemo.tools.lib import eval_report
from teledemo.tools.lib.eval_report import Trial


@pytest.mark.parametrize(
    ("wins", "n", "low", "high"),
    [
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (40, 50, 0.6696, 0.8876),
    ],
)
def test_the_wilson_interval_has_its_textbook_values(wins, n, low, high):
    got = eval_report.wilson_interval(wins, n)
    assert got == pytest.approx((low, high), abs=1e-4)


def test_a_summary_adds_up_its_trials():
    trials = [
        Trial(seed=7, success=True, duration_s=6.0, time_to_success_s=5.5, ticks=180),
        Trial(seed=8, success=False, duration_s=20.0, interventions=2, human_share=0.5),
        Trial(seed=9, success=True, duration_s=8.0, time_to_success_s=7.5, ticks=240),
    ]
    trials[1].ticks, trials[1].missed_deadlines = 600, 3
    row = eval_report.summarize("policy", trials, {"robot/state": [10.0, 20.0, 30.0]})
    assert row["successes"] == 2 and row["success_rate"] == pytest.approx(2 / 3)
    assert row["time_to_success_s"] == {"p50": 6.5, "p90": pytest.approx(7.3)}
    assert row["interventions"] == 2 and row["human_share"] == pytest.approx(0.5 / 3)
    assert (row["missed_deadlines"], row["ticks"]) == (3, 1020)
    assert row["observation_age_ms"]["robot/state"]["p50"] == 20.0
    assert [t["seed"] for t in row["per_trial"]] == [7, 8, 9]
    text = "\n".join(eval_report.row_lines(row))
    assert "success 2/3 = 0.67 (95% Wilson interval 0.21-0.94)" in text
    assert "p50 6.5 s, p90 7.3 s" in text and "missed deadlines 3 of 1020 ticks" in text
    assert "2 intervention(s), 50% human" in eval_report.trial_line(2, trials[1])
    assert eval_report.row_lines(eval_report.summarize("policy", [])) == ["policy: no trials ran"]


def test_the_contact_sheet_frames_each_last_frame_by_its_outcome(tmp_path):
    red = np.zeros((48, 64, 3), np.uint8)
    red[..., 0] = 255
    trials = [
        Trial(seed=s, success=s % 2 == 0, duration_s=1.0, time_to_success_s=1.0) for s in range(7)
    ]
    frames = [red] * 6 + [None]  # a trial with no frame gets a grey cell
    path = eval_report.contact_sheet(frames, trials, tmp_path / "sheet.png", columns=5)
    sheet = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert sheet.shape == (2 * (192 + 24), 5 * 256, 3)
    assert tuple(sheet[1, 1]) == (40, 160, 40)  # seed 0 succeeded: green frame
    assert tuple(sheet[1, 257]) == (200, 40, 40)  # seed 1 failed: red frame
    assert tuple(sheet[100, 128]) == (255, 0, 0)  # the frame itself
    assert tuple(sheet[216 + 100, 256 + 128]) == (200, 200, 200)  # seed 6: no frame
