"""casstereo_ros.sync: exact and approximate pairing of four streams (pure Python)."""
import pytest

from casstereo_ros.sync import TimeSynchronizer

STREAMS = ("left_image", "right_image", "left_info", "right_info")
MS = 1_000_000


def feed(sync, stamps_by_stream):
    """Add (stream, stamp_ms) in order; return the stamps (ms) of the emitted sets."""
    out = []
    for stream, stamp in stamps_by_stream:
        matched = sync.add(stream, stamp * MS, (stream, stamp))
        if matched is not None:
            assert [m[0] for m in matched] == list(STREAMS)
            out.append(tuple(m[1] for m in matched))
    return out


def test_exact_emits_once_all_four_stamps_are_in_any_order():
    sync = TimeSynchronizer(STREAMS)
    sets = feed(sync, [("right_info", 10), ("left_image", 10), ("left_info", 10), ("right_image", 10)])
    assert sets == [(10, 10, 10, 10)]
    assert sync.stats.matched == 1


def test_exact_discards_older_unmatched_messages_and_counts_them():
    sync = TimeSynchronizer(STREAMS)
    sets = feed(sync, [("left_image", 10), ("left_info", 10), ("right_info", 10),  # right image lost
                       ("left_image", 20), ("left_info", 20), ("right_info", 20), ("right_image", 20)])
    assert sets == [(20, 20, 20, 20)]
    assert sync.stats.discarded == {"left_image": 1, "right_image": 0, "left_info": 1, "right_info": 1}


def test_queue_size_bounds_each_stream():
    sync = TimeSynchronizer(STREAMS, queue_size=2)
    feed(sync, [("left_image", t) for t in (10, 20, 30, 40)])
    assert sync.stats.discarded["left_image"] == 2
    assert feed(sync, [("right_image", 10), ("left_info", 10), ("right_info", 10)]) == []
    assert feed(sync, [("right_image", 40), ("left_info", 40), ("right_info", 40)]) == [(40,) * 4]


def test_approximate_pairs_nearest_stamps_within_tolerance():
    sync = TimeSynchronizer(STREAMS, approximate=True, tolerance_ns=5 * MS)
    sets = feed(sync, [("left_image", 100), ("left_info", 100), ("right_info", 103),
                       ("right_image", 97)])
    assert sets == []  # right_image may still get nearer than 97
    sets = feed(sync, [("right_image", 131)])
    assert sets == [(100, 97, 100, 103)]


def test_approximate_tolerance_rejects_far_stamps_and_zero_means_unbounded():
    bounded = TimeSynchronizer(STREAMS, approximate=True, tolerance_ns=5 * MS)
    frames = [("left_image", 100), ("left_info", 100), ("right_info", 100), ("right_image", 120)]
    assert feed(bounded, frames) == []
    unbounded = TimeSynchronizer(STREAMS, approximate=True)
    assert feed(unbounded, frames) == [(100, 120, 100, 100)]


def test_approximate_prefers_the_newest_ready_set():
    sync = TimeSynchronizer(STREAMS, approximate=True, tolerance_ns=2 * MS)
    frames = []
    for t in (100, 133):
        frames += [("left_image", t), ("left_info", t), ("right_info", t)]
    assert feed(sync, frames) == []
    assert feed(sync, [("right_image", 134)]) == [(133, 134, 133, 133)]
    assert sync.stats.discarded["left_image"] == 1


def test_time_jump_back_resets_and_repeated_stamp_is_dropped():
    sync = TimeSynchronizer(STREAMS)
    feed(sync, [("left_image", 50), ("left_info", 50)])
    assert feed(sync, [("left_image", 50)]) == []
    assert sync.stats.non_monotonic["left_image"] == 1
    sets = feed(sync, [("left_image", 10), ("left_info", 10), ("right_info", 10), ("right_image", 10)])
    assert sets == [(10,) * 4]  # after the jump back the streams start afresh
    assert sync.stats.non_monotonic["left_image"] == 2
    assert sync.stats.discarded["left_image"] == 1 and sync.stats.discarded["left_info"] == 1


def test_stats_carry_over_to_a_replacement():
    first = TimeSynchronizer(STREAMS)
    feed(first, [("left_image", t) for t in range(0, 70, 10)])
    second = TimeSynchronizer(STREAMS, queue_size=3, stats=first.stats)
    assert second.stats.discarded["left_image"] == 2


def test_bad_arguments():
    with pytest.raises(ValueError, match="distinct"):
        TimeSynchronizer(("a", "a"))
    with pytest.raises(ValueError, match="queue_size"):
        TimeSynchronizer(STREAMS, queue_size=0)
    with pytest.raises(ValueError, match="tolerance"):
        TimeSynchronizer(STREAMS, tolerance_ns=-1)
    with pytest.raises(KeyError, match="depth"):
        TimeSynchronizer(STREAMS).add("depth", 0, None)
