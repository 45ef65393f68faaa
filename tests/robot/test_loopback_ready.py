"""The sim bridge's readiness check (robot/loopback.py): a handshake that is not through yet when one
try gives up is retried; a refused one is final."""

from __future__ import annotations

import pytest

from lerobot_fbwm.robot import loopback
from lerobot_fbwm.robot.links import BridgeAuthError


class _Running:
    returncode = None

    def poll(self):
        return None


def _client(outcomes: list[str]):
    """A BridgeClient stand-in whose hello tries give ``outcomes`` in turn: "slow" (connected, the
    handshake not through), "refused" (a key mistake), "timeout", "ok"."""
    calls = []

    class Client:
        def __init__(self, *args, **kwargs):
            self.refused = False

        def hello(self, timeout_s):
            outcome = outcomes[len(calls)]
            calls.append(outcome)
            if outcome in ("slow", "refused"):
                self.refused = outcome == "refused"
                raise BridgeAuthError("the CURVE handshake with the bridge failed")
            if outcome == "timeout":
                raise TimeoutError("no connection")

        def handshake_refused(self):
            return self.refused

        def close(self):
            pass

    return Client, calls


@pytest.fixture
def bridge(tmp_path):
    process = loopback.SimBridgeProcess(log_path=tmp_path / "bridge.log")
    process.proc = _Running()
    return process


def test_a_handshake_still_in_progress_is_retried_until_the_bridge_answers(bridge, monkeypatch):
    client, calls = _client(["timeout", "slow", "slow", "ok"])
    monkeypatch.setattr(loopback, "BridgeClient", client)
    bridge._wait_ready(30.0)
    assert calls == ["timeout", "slow", "slow", "ok"]


def test_a_refused_handshake_is_reported_at_once(bridge, monkeypatch):
    client, calls = _client(["slow", "refused", "ok"])
    monkeypatch.setattr(loopback, "BridgeClient", client)
    with pytest.raises(BridgeAuthError, match="CURVE handshake"):
        bridge._wait_ready(30.0)
    assert calls == ["slow", "refused"]


def test_a_bridge_that_never_comes_up_is_stopped(bridge, monkeypatch):
    stopped = []

    def refuse(timeout_s):
        raise BridgeAuthError("refused")

    bridge.proc = None  # not started yet
    monkeypatch.setattr(loopback.subprocess, "Popen", lambda *args, **kwargs: _Running())
    monkeypatch.setattr(bridge, "_wait_ready", refuse)
    monkeypatch.setattr(bridge, "stop", lambda: stopped.append(True))
    with pytest.raises(BridgeAuthError):
        bridge.start()
    assert stopped == [True]
