"""The soak checks flag what they are meant to flag (so tests/robot/test_soak.py cannot pass vacuously)."""

from __future__ import annotations

import copy
import json
import os
import time

import numpy as np
import pytest

from tests.fbwm_helpers import make_synthetic_dataset
from tools.soak import checks
from tools.soak.faults import make_plan
from tools.soak.runner import LoadSampler, cpu_hog, session_deadline


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 3-episode dataset and the probe's record of it (the values LeRobot was handed, frame by frame)."""
    root = tmp_path_factory.mktemp("soak_checks") / "data"
    dataset = make_synthetic_dataset(
        "local/soak_checks", root, num_episodes=3, episode_length=6, image_size=None
    )
    table = dataset.hf_dataset.with_format("numpy")[:]
    episodes = []
    for e in range(3):
        rows = np.flatnonzero(table["episode_index"] == e)
        frames = [
            checks.ProbeFrame(
                t=float(i),
                episode=e,
                index=int(j),
                state=list(map(float, table["observation.state"][i])),
                action=list(map(float, table["action"][i])),
                seq=100 * e + j,
                sid="plugin",
            )
            for j, i in enumerate(rows)
        ]
        episodes.append(checks.ProbeEpisode(0, e, frames, saved_at=float(e), interrupted=False))
    return "local/soak_checks", root, episodes


def test_an_intact_dataset_passes(recorded):
    repo_id, root, episodes = recorded
    report = checks.check_dataset(repo_id, root, episodes)
    assert [e["status"] for e in report["episodes"]] == ["ok"] * 3
    assert report["lost"] == report["corrupted"] == report["unexpected"] == report["dataset_problems"] == []


def test_a_changed_value_a_missing_frame_and_a_lost_episode_are_flagged(recorded):
    repo_id, root, episodes = recorded
    altered = copy.deepcopy(episodes)
    altered[0].frames[2].state[1] += 1e-3  # what was recorded is not what is on disk
    altered[1].frames.pop()  # the recorder saved one frame fewer than the dataset holds
    extra = copy.deepcopy(altered[2])
    altered.append(extra)  # the recorder saved a 4th episode the dataset lacks
    report = checks.check_dataset(repo_id, root, altered)
    status = [e["status"] for e in report["episodes"]]
    assert "observation.state differs" in status[0]
    assert "saved 5 frames, the dataset has 6" in status[1]
    assert status[2] == "ok"
    assert report["corrupted"] == [0, 1] and report["lost"] == [3]


def test_a_half_written_episode_on_disk_is_flagged(recorded, tmp_path):
    import shutil

    repo_id, root, episodes = recorded
    copy_root = tmp_path / "data"
    shutil.copytree(root, copy_root)
    info_path = copy_root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["total_frames"] += 3  # info.json written, the frames never were
    info_path.write_text(json.dumps(info))
    report = checks.check_dataset(repo_id, copy_root, episodes)
    assert any("info.json says" in p for p in report["dataset_problems"]), report["dataset_problems"]


def test_command_ages_stale_targets_and_unexecuted_frames():
    w = 0.5
    events = [
        {"event": "start", "t": 0.0, "pid": 1},
        {"event": "hello", "t": 0.0, "sid": "plugin", "client": "x", "max_command_age_s": w},
        {"event": "command", "t": 1.0, "sid": "plugin", "seq": 1, "age": 0.01, "applied": True},
        {"event": "command", "t": 1.1, "sid": "plugin", "seq": 2, "age": 0.2, "applied": True},
        # tracked until the hold at 2.0: sent at 0.9, older than the window from 1.4 on
        {"event": "hold", "t": 2.0, "why": "no fresh command: the target is older than 0.50 s"},
        {"event": "command", "t": 3.0, "sid": "plugin", "seq": 3, "age": 0.9, "applied": False},
    ]
    report = checks.bridge_report(events, [], w)
    assert report["commands_executed"] == 2 and report["command_age_max_ms"] == pytest.approx(200.0)
    assert report["stale_acting_max_s"] == pytest.approx(0.6)
    assert report["commands_dropped_stale"] == 1 and report["dropped_age_max_ms"] == pytest.approx(900.0)
    # Time the bridge was frozen does not count: a paused sim arm does not move.
    frozen = [{"kind": "stall", "start": 1.5, "end": 2.5, "pid": 1}]
    assert checks.bridge_report(events, frozen, w)["stale_acting_max_s"] == pytest.approx(0.1)
    frames = [checks.ProbeFrame(1.0, 0, 0, None, None, obs_t=0.95, seq=1, sid="plugin")]
    frames.append(checks.ProbeFrame(3.0, 0, 1, None, None, obs_t=2.95, seq=3, sid="plugin"))
    episode = checks.ProbeEpisode(0, 0, frames, 4.0, interrupted=True)
    # A complete episode whose last frame's command (seq 4) the bridge never logged as applied.
    tail = [checks.ProbeFrame(5.0, 1, 0, None, None, obs_t=4.95, seq=4, sid="plugin")]
    complete = checks.ProbeEpisode(0, 1, tail, 6.0, interrupted=False)
    found = checks.unanswered_frames(
        [episode, complete], report["applied"], [{"kind": "kill", "start": 2.9, "end": 3.5}]
    )
    assert found["never_executed"] == [
        {"episode": 0, "index": 1, "interrupted": True},
        {"episode": 1, "index": 0, "interrupted": False},
    ]
    assert found["never_executed_in_complete_episodes"] == [{"episode": 1, "index": 0, "interrupted": False}]
    assert found["captured_during_fault"] == [
        {"episode": 0, "index": 1, "interrupted": True, "fault": "kill"}
    ]


def test_the_probe_events_pair_each_frame_with_its_confirmed_command():
    events = [
        {"event": "session", "t": 0.0, "pid": 7},
        {"event": "connect", "t": 0.1, "sid": "plugin"},
        {"event": "obs", "t": 0.2, "state_received": 0.19},
        {"event": "send", "t": 0.21, "seq": 5, "confirm_s": 0.004},
        {"event": "frame", "t": 0.22, "episode": 0, "index": 0, "state": [0.0], "action": [1.0]},
        {"event": "obs", "t": 0.3, "state_received": 0.29},
        {"event": "send_error", "t": 0.8, "error": "CommandNotExecutedError: ... seq 6 ..."},
        {"event": "save", "t": 0.9, "episode": 0, "length": 1, "during_exception": "CommandNotExecutedError"},
        {"event": "exit", "t": 1.0, "error": "CommandNotExecutedError: ..."},
    ]
    (session,) = checks.parse_probe(events)
    (episode,) = session.episodes
    (frame,) = episode.frames  # the tick whose command was not confirmed added no frame
    assert (frame.seq, frame.sid, frame.confirm_s, frame.obs_t) == (5, "plugin", 0.004, 0.2)
    assert episode.interrupted and session.send_errors == ["CommandNotExecutedError: ... seq 6 ..."]


def test_a_belief_carried_into_an_episode_is_flagged():
    session = checks.Session(0, 1, 0.0)
    session.policy_events = [
        ("reset", {"held": 0, "cleared": True}),
        ("select", {"observed": 1, "t": 1.0}),
        ("select", {"observed": 2, "t": 2.0}),
        ("reset", {"held": 2, "cleared": True}),
        ("select", {"observed": 3, "t": 3.0}),  # the reset did not clear it
    ]
    session.resets = [ev for kind, ev in session.policy_events if kind == "reset"]
    report = checks.observer_report([session])
    assert report["episode_starts_checked"] == 2
    assert report["belief_carried_over"] == [{"session": 0, "observed": 3, "t": 3.0}]


def test_the_fault_plan_is_seeded_and_checks_its_input():
    plan = make_plan(seed=4, faults=6, attempts=10, episode_time_s=2.0)
    assert plan == make_plan(seed=4, faults=6, attempts=10, episode_time_s=2.0)
    assert len(plan) == 6 and len({s.attempt for s in plan}) == 6
    assert {s.kind for s in plan} == {"kill", "stall"}
    assert all(0 <= s.offset_s <= 2.6 and 0.2 <= s.duration_s <= 2.0 for s in plan)
    with pytest.raises(ValueError, match="unknown fault kinds"):
        make_plan(0, 2, 4, 1.0, kinds=("kill", "reboot"))
    with pytest.raises(ValueError, match="attempts > 0"):
        make_plan(0, 2, 0, 1.0)


def test_the_cpu_hog_runs_beside_the_block_at_its_niceness_and_is_gone_after():
    with cpu_hog(2, nice=19) as hogs:
        assert len(hogs) == 2 and all(hog.poll() is None for hog in hogs)
        # `nice -n 19` execs the hog: the same pid, at niceness 19 once it runs.
        assert _wait(lambda: [os.getpriority(os.PRIO_PROCESS, hog.pid) for hog in hogs] == [19, 19])
        sampler = LoadSampler(period_s=0.05)
        assert _wait(lambda: len(sampler.samples) >= 2)
        sampler.stop()
    assert all(hog.returncode is not None for hog in hogs)  # killed and reaped
    assert all(isinstance(load, float) and load >= 0 for _, load in sampler.samples)


def _wait(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_slow_start_is_not_a_hang_but_a_session_that_never_connects_is():
    # A loaded host: LeRobot took 180 s to connect the robot; the episodes' 154 s count from there.
    assert (
        session_deadline(started=0.0, connected_at=180.0, session_timeout_s=154.0, startup_timeout_s=600.0)
        == 334.0
    )
    # Never connected: hung once the start-up limit has passed, whatever the episodes' budget.
    assert session_deadline(0.0, None, 154.0, 600.0) == 600.0
