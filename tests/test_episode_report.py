"""The inspect report's view of who was in control: the operator's corrections as spans."""

from teledemo.tools.lib.episode_report import control_line, control_spans


def test_control_spans_follow_the_source_and_the_line_counts_takeovers():
    rows = [
        (0.0, {"source": "policy"}),
        (1.0, {"source": "policy"}),
        (2.0, {"source": "human"}),
        (3.0, {"source": "human"}),
        (4.0, {"source": "policy"}),
        (6.0, {"source": "paused"}),
        (7.0, {"source": "human"}),
        (8.0, {"source": "human"}),
    ]
    spans = control_spans(rows)
    assert spans == [
        (0.0, 2.0, "policy"),
        (2.0, 4.0, "human"),
        (4.0, 6.0, "policy"),
        (6.0, 7.0, "paused"),
        (7.0, 8.0, "human"),
    ]
    assert control_line(spans) == (
        "control: 1 takeover(s) from the policy, human in control 38% of the time"
    )
    assert control_spans([]) == []
