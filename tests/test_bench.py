"""The bench's stop figures: each stop paired with its own reply and saved status."""

from teledemo.tools.bench import stop_delays

MS = 1_000_000


def test_each_stop_is_timed_to_its_own_reply_and_its_own_saved_status():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}  # request and reply stamps
    saved = {4: 23_400 * MS, 3: 350 * MS}
    assert stop_delays(stops, saved) == ([1.0, 2.0], [350.0, 400.0], 0)


def test_a_saved_status_never_seen_is_counted_not_matched_to_another_episode():
    stops = {3: (0, 1 * MS), 4: (23_000 * MS, 23_002 * MS)}
    assert stop_delays(stops, {4: 23_400 * MS}) == ([1.0, 2.0], [400.0], 1)
