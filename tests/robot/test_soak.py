"""Short soak runs of recording, rollout and serving with faults (``examples/soak_*.py``, long runs by hand).

Recording: 10 episodes of ``lerobot-record`` through the sim bridge with 3 bridge faults (kill + restart,
SIGSTOP / SIGCONT), resumed with ``--resume=true`` after each. Rollout: 5 episodes of ``lerobot-rollout``
of an fbwm trained on those recordings, with 2 faults. Serving: 200 chunks of ``lerobot-fbwm-policy-server``
to two alternating (sometimes overlapping) robot clients, with one server restart. Each run's report is
checked: the dataset read back with ``LeRobotDataset`` against what the recording process recorded, the
age of every command the arm executed, observer resets, server memory and latency.
"""

from __future__ import annotations

import pytest

from examples import soak_record, soak_rollout, soak_serving
from tools.soak.checkpoint import build_checkpoint

pytestmark = [pytest.mark.slow, pytest.mark.soak]

WATCHDOG_S = 0.5
FPS = 10
# What a fault may legitimately end a session with: the robot's watchdog or lost link, a command the bridge
# did not confirm (it was frozen, died with the command, or dropped it as stale), or the scripted
# teleoperator's request timing out (never an ImportError, a crash in LeRobot, or a hang).
FAULT_ERRORS = {
    "WatchdogError",
    "CommandNotDeliveredError",
    "CommandNotExecutedError",
    "TimeoutError",
    "BridgeConnectionError",
}


def _assert_dataset_intact(report: dict) -> None:
    assert report["episodes_lost"] == 0, report["episode_checks"]
    assert report["episodes_corrupted"] == 0, [e for e in report["episode_checks"] if e["status"] != "ok"]
    assert report["episodes_unexpected"] == 0 and report["dataset_problems"] == []
    assert report["leftover_temp_files"] == 0
    checks = report["episode_checks"]
    assert len(checks) == report["episodes_on_disk"] == report["episodes_saved_by_recorder"]
    assert all(e["status"] == "ok" and e["length"] >= 1 for e in checks), checks


def _assert_faults_and_sessions(report: dict, faults: int) -> None:
    assert report["faults_done"] == report["faults_planned"] == faults, report["faults"]
    assert report["fault_errors"] == [] and report["unplanned_bridge_exits"] == 0
    assert report["sessions_hung"] == 0, report["session_results"]
    assert set(report["session_errors"]) <= FAULT_ERRORS, report["session_results"]
    # At least one fault ended a session, and a later session resumed the dataset and finished.
    assert sum(report["session_errors"].values()) >= 1
    assert any(s["resume"] and s["returncode"] == 0 for s in report["session_results"]), report[
        "session_results"
    ]


def _assert_no_stale_command(report: dict) -> None:
    commands = report["commands"]
    assert commands["commands_executed"] > 0
    # Every saved frame's command was executed by the arm, by the bridge's own log, in complete and
    # interrupted episodes alike: send_action returns only once the bridge has acknowledged the command.
    assert report["frames_never_executed"] == 0, report["frame_details"]
    assert report["command_confirm_ms"]["p50"] is not None
    assert commands["command_age_max_ms"] <= 1000 * WATCHDOG_S, commands
    assert commands["stale_acting_max_s"] <= WATCHDOG_S, commands


@pytest.fixture(scope="module")
def record_report(tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("soak_record")
    return soak_record.main(
        [
            "--episodes=10",
            "--faults=3",
            "--episode_time_s=1.5",
            f"--fps={FPS}",
            f"--watchdog_s={WATCHDOG_S}",
            "--stall_s=0.3,1.5",
            "--downtime_s=0.2,0.8",
            "--seed=1",
            f"--work_dir={work}",
            f"--output={work / 'report.json'}",
        ]
    )


def test_recording_through_bridge_faults_loses_and_corrupts_nothing(record_report):
    report = record_report
    assert report["episodes_on_disk"] == 10
    _assert_dataset_intact(report)
    _assert_faults_and_sessions(report, faults=3)
    assert report["fault_kinds"]["kill"] >= 1 and report["fault_kinds"]["stall"] >= 1
    _assert_no_stale_command(report)


@pytest.fixture(scope="module")
def checkpoint(record_report, tmp_path_factory):
    """A tiny fbwm trained on the soak's own recordings (the follower's head + wrist cameras)."""
    work = tmp_path_factory.mktemp("soak_checkpoint")
    demos = record_report["work_dir"] + "/dataset"
    return build_checkpoint(work, demos=demos, repo_id=soak_record.REPO_ID, train_steps=2)


def test_rollout_through_bridge_faults_resets_the_observer_and_sends_no_stale_command(checkpoint, tmp_path):
    report = soak_rollout.main(
        [
            "--episodes=5",
            "--faults=2",
            "--episode_time_s=1.5",
            f"--fps={FPS}",
            f"--watchdog_s={WATCHDOG_S}",
            "--stall_s=0.6,1.5",
            "--downtime_s=0.2,0.8",
            "--seed=2",
            f"--checkpoint={checkpoint}",
            f"--work_dir={tmp_path}",
            f"--output={tmp_path / 'report.json'}",
        ]
    )
    assert report["episodes_complete"] == 5
    _assert_dataset_intact(report)
    _assert_faults_and_sessions(report, faults=2)
    _assert_no_stale_command(report)
    observer = report["observer"]
    assert observer["resets_not_cleared"] == 0
    # Every episode start, the first of each session after a fault included, began from one latent.
    assert observer["belief_carried_over"] == []
    assert observer["episode_starts_checked"] >= report["episodes_on_disk"]


def test_serving_through_reconnects_and_a_restart_stays_flat(checkpoint, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    report = soak_serving.main(
        [
            "--chunks=200",
            "--restarts=1",
            "--overlap=0.5",
            "--chunks_per_connection=15,35",
            "--cameras=head,wrist",
            "--warmup_chunks=30",
            "--seed=3",
            f"--checkpoint={checkpoint}",
            f"--work_dir={tmp_path}",
            f"--output={tmp_path / 'report.json'}",
        ]
    )
    assert report["chunks"] >= 200 and report["server_restarts"] == 1 and report["server_processes"] == 2
    # Each connection starts its own observer, and no client gets a chunk made from another's observation.
    assert report["connections_checked"] >= report["connections"] >= 4
    assert report["observer_problems"] == []
    assert report["foreign_chunks"] == 0
    assert report["overlapping_handovers"] >= 1
    assert report["client_errors"].get("FAILED_PRECONDITION", 0) >= 1  # the replaced client was told
    # Resident memory after warm-up stays within 10 % in every server process.
    assert len(report["server_rss"]) == 2, report["server_rss"]
    assert all(abs(r["drift"]) <= 0.10 for r in report["server_rss"]), report["server_rss"]
    latency = report["latency_ms"]
    assert latency["last_quarter_p50"] <= 2 * latency["first_quarter_p50"] + 50, latency
    assert latency["last_quarter_p99"] <= 3 * latency["first_quarter_p99"] + 100, latency
    # The killed server's client ran at most what it had queued, then its arm stood still; once the
    # server was back, the old client was told to restart and got no action.
    for kill in report["kills"]:
        assert kill["actions_after_kill"] <= 4 + 1 and kill["actions_in_the_last_second"] == 0, kill
        assert kill["told_to_restart"] >= 1 and kill["actions_after_restart"] == 0, kill
