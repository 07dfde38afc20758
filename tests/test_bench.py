"""The bench's pairing of episode stops with the logger's answers, on recorded timelines."""

from teledemo.tools.bench import answer_delays

MS = 1_000_000


def test_each_stop_gets_its_own_answer_even_one_seen_a_hair_before_it():
    stops = [0, 23_000 * MS, 46_000 * MS]
    answers = [1 * MS, 23_000 * MS - 20_000, 46_000 * MS + 2 * MS]  # the 2nd seen 20 us early
    delays, unseen = answer_delays(stops, answers)
    assert delays == [1.0, -0.02, 2.0] and unseen == 0


def test_a_stop_whose_answer_was_lost_is_counted_not_matched_to_the_next_episode():
    stops = [0, 23_000 * MS, 46_000 * MS]
    answers = [1 * MS, 46_000 * MS + 2 * MS]
    delays, unseen = answer_delays(stops, answers)
    assert delays == [1.0, 2.0] and unseen == 1
