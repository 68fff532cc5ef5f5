"""The pair scheduler's bookkeeping: pairs as soon as possible, re-sends, passes complete."""

import numpy as np

from nodes.stereo.pairs import along_track_pairs, pair_id, pairs_with
from nodes.stereo.schedule import PairScheduler


def test_pairs_each_image_with_two_before_and_two_after():
    pairs = along_track_pairs(range(6))
    assert len(pairs) == 5 + 4
    for s in range(6):
        partners = {b for a, b in pairs if a == s} | {a for a, b in pairs if b == s}
        assert partners == {t for t in range(s - 2, s + 3) if t != s and 0 <= t < 6}
    assert pairs_with(3, [0, 1, 5, 4]) == [(1, 3), (3, 4), (3, 5)]
    assert pair_id("cam1", 3, 5) == "cam1/3-5"


def feed(s, order, quality="preview"):
    jobs = []
    for st, cam in order:
        fid = f"{st}/{cam}"
        jobs += s.add_frame(fid, st, cam, np.zeros((4, 4), np.uint8))
        jobs += s.add_pose(fid, quality, np.eye(3), np.array([0.1 * st, 0, 2.5]))
    return jobs


def test_jobs_as_soon_as_frames_and_poses_are_there_in_any_order():
    s = PairScheduler()
    order = [(st, cam) for st in (0, 2, 1, 4, 3) for cam in ("cam0", "cam1")]
    jobs = feed(s, order)
    ids = [j.pair_id for j in jobs]
    assert len(ids) == len(set(ids)) == 2 * 7  # 5 stations: 4 + 3 pairs a camera
    assert ids[:2] == ["cam0/0-2", "cam1/0-2"]  # station 2 pairs with 0 at once
    j = jobs[0]
    arr = s.pair_arrays(j)
    assert j.left_id == "0/cam0" and arr["C_right"][0] == 0.2
    # a frame without its pose makes no job; the pose then does
    assert s.add_frame("5/cam0", 5, "cam0", np.zeros((4, 4), np.uint8)) == []
    assert [j.pair_id for j in s.add_pose("5/cam0", "preview", np.eye(3), np.zeros(3))] == [
        "cam0/3-5",
        "cam0/4-5",
    ]


def test_resend_and_completion_once():
    s = PairScheduler()
    jobs = feed(s, [(st, "cam0") for st in range(4)])
    for j in jobs:
        j.sent_at = 0.0
    assert s.completed() == []  # not closed yet
    s.close_pass("preview", 4)
    for j in jobs[:-1]:
        assert s.answered("preview", j.pair_id)
    assert not s.answered("preview", jobs[0].pair_id)  # a duplicate answer
    assert s.due(5.0, 10.0) == ([], [])
    late, given_up = s.due(11.0, 10.0)
    assert [j.pair_id for j in late] == [jobs[-1].pair_id] and late[0].attempt == 1 and not given_up
    assert s.completed() == [] and s.outstanding() == 1
    s.answered("preview", jobs[-1].pair_id)
    assert s.completed() == [("preview", len(jobs))] and s.completed() == []


def test_refined_pass_is_made_whole_with_refined_poses():
    s = PairScheduler()
    feed(s, [(st, cam) for st in range(4) for cam in ("cam0", "cam1")])
    for st in range(4):
        for cam in ("cam0", "cam1"):
            assert (
                s.add_pose(
                    f"{st}/{cam}", "refined", np.eye(3), np.array([0.1 * st + 0.001, 0, 2.5])
                )
                == []
            )
    jobs = s.close_pass("refined", 8)
    assert len(jobs) == 2 * 5 and {j.pass_id for j in jobs} == {"refined"}
    assert s.pair_arrays(jobs[0])["C_left"][0] == 0.001  # the refined poses
    assert s.close_pass("refined", 8) == []  # not twice
    for j in jobs:
        s.answered("refined", j.pair_id)
    assert ("refined", 10) in s.completed()


def test_pass_waits_for_the_announced_frames():
    # frames and poses travel on two topics: the poses (and poses_complete) may come first
    s = PairScheduler()
    for st in range(3):
        assert s.add_pose(f"{st}/cam0", "preview", np.eye(3), np.array([0.1 * st, 0, 2.5])) == []
    assert s.close_pass("preview", 3) == [] and s.completed() == []
    jobs = []
    for st in range(3):
        jobs += s.add_frame(f"{st}/cam0", st, "cam0", np.zeros((4, 4), np.uint8))
    assert sorted(j.pair_id for j in jobs) == ["cam0/0-1", "cam0/0-2", "cam0/1-2"]
    assert s.completed() == []  # closed now, but nothing answered yet
    for j in jobs:
        s.answered("preview", j.pair_id)
    assert s.completed() == [("preview", 3)]
    # the refined pass too waits for its poses
    assert s.close_pass("refined", 3) == []
    s.add_pose("0/cam0", "refined", np.eye(3), np.zeros(3))
    s.add_pose("1/cam0", "refined", np.eye(3), np.zeros(3))
    assert len(s.add_pose("2/cam0", "refined", np.eye(3), np.zeros(3))) == 3


def closed_pass(max_attempts=3, n=4):
    s = PairScheduler(max_attempts=max_attempts)
    jobs = feed(s, [(st, "cam0") for st in range(n)])
    s.close_pass("preview", n)
    for j in jobs:
        j.sent_at = 0.0
    return s, jobs


def test_a_failure_that_would_repeat_is_not_sent_again_and_the_pass_completes_without_it():
    s, jobs = closed_pass()
    bad = jobs[1].pair_id
    assert s.failed("preview", bad, "disparity range 32 px", False, 1) == (
        "failed",
        {"reason": "disparity range 32 px", "attempts": 1},
    )
    assert s.failed("preview", bad, "again", False, 1) == ("ignored", None)
    assert s.is_answered(jobs[1]) and s.outstanding() == len(jobs) - 1
    assert s.due(1e9, 10.0)[0] == [j for j in jobs if j.pair_id != bad]  # it is not due
    for j in jobs:
        s.answered("preview", j.pair_id)  # an answer to a failed job after all: taken
    assert s.completed() == [("preview", len(jobs))]


def test_a_retryable_failure_is_sent_at_most_max_attempts_times():
    s, jobs = closed_pass(max_attempts=3)
    j = jobs[0]
    for attempt in (1, 2):
        verdict, job = s.failed("preview", j.pair_id, "MemoryError", True, attempt)
        assert verdict == "resend" and job is j and j.attempt == attempt
    # the answer of an attempt already re-sent changes nothing
    assert s.failed("preview", j.pair_id, "MemoryError", True, 2) == ("ignored", None)
    verdict, rec = s.failed("preview", j.pair_id, "MemoryError", True, 3)
    assert verdict == "failed" and rec["attempts"] == 3
    for k in jobs[1:]:
        s.answered("preview", k.pair_id)
    assert s.completed() == [("preview", len(jobs) - 1)]
    assert not s.answered("preview", j.pair_id)  # announced without it: too late


def test_a_job_never_answered_is_given_up_after_max_attempts_timeouts():
    s, jobs = closed_pass(max_attempts=2)
    for k in jobs[1:]:
        s.answered("preview", k.pair_id)
    again, given_up = s.due(11.0, 10.0)
    assert again == [jobs[0]] and given_up == [] and jobs[0].attempt == 1
    jobs[0].sent_at = 11.0
    assert s.due(20.0, 10.0) == ([], [])
    again, given_up = s.due(22.0, 10.0)
    assert again == [] and given_up == [jobs[0]]
    assert "2 attempt(s)" in s.passes["preview"].failed[jobs[0].pair_id]["reason"]
    assert s.completed() == [("preview", len(jobs) - 1)] and s.outstanding() == 0
