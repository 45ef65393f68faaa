"""Round-trip latency through the loopback bridge (plugin <-> ZMQ <-> bridge sim), without and with CURVE.

Two bridges run side by side, one plain and one with CURVE keys (authentication and encryption on both
sockets, as on the robot), and every measurement alternates between them, so the two columns see the
same machine load. Two round trips:

* ``request_reply``: a request on the command channel and its reply (``hello`` -> ``welcome``): the
  transport alone, where the cost of CURVE shows;
* ``command_to_fresh_state``: a command, until the first state the bridge sampled after applying it (its
  ``cmd_seq`` echoes the command's ``seq``): plugin send, ZMQ, the bridge picking the command up, the
  backend applying it (sim: the next control tick), publishing, and the plugin receiving and decoding the
  state. This is what the control loop sees. All timing on the plugin's clock. Most of it is the wait for
  the next tick, uniform over one period, so its p50 carries a sampling error of about
  ``period / (2 sqrt(commands))``; ``p50_ci95_ms`` gives a bootstrap interval.
* ``state_transit``: from the bridge sampling that state (its ``stamp``, the same clock on loopback) to
  the plugin holding it decoded: the state path alone (publish, encryption, ZMQ, decode), no tick wait.

    python examples/benchmark_bridge_latency.py --rates 10 15 --commands 200 --out latency.json

Targets: p50 <= 1.5 control periods at 15 Hz (100 ms); CURVE / plain p50 <= 1.10 for both round trips.
Measured: docs/results/benchmark_bridge_latency_curve_2cpu.json, docs/real_robot.md section 9.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from lerobot_fbwm.robot import protocol as P
from lerobot_fbwm.robot.links import ZmqLink
from lerobot_fbwm.robot.loopback import SimBridgeProcess

VARIANTS = ("plain", "curve")
CURVE_TARGET = 1.10


def _percentiles(samples_s: list[float], ci: bool = False) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1000.0
    out: dict = {
        "n": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }
    if ci:  # bootstrap 95 % interval of the median
        rng = np.random.default_rng(1)
        medians = np.median(rng.choice(ms, size=(2000, ms.size)), axis=1)
        out["p50_ci95_ms"] = [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))]
    return out


def _link(bridge: SimBridgeProcess) -> ZmqLink:
    keys = bridge.keys
    return ZmqLink(
        "127.0.0.1",
        bridge.state_port,
        bridge.cmd_port,
        P.MODE_COMMAND,
        ["head", "wrist"],
        10.0,
        1.0,
        client="benchmark",
        server_public_key=str(keys.server_public) if keys else None,
        client_key=str(keys.client_secret) if keys else None,
    )


def measure(
    rate_hz: float, commands: int, pings: int, image_size: int, log_dir: Path, keys: P.KeyFiles
) -> dict:
    """Plain and CURVE bridges at ``rate_hz``: ``commands`` commands each, paced at that rate, and
    ``pings`` request/reply round trips each, alternating between the two."""
    args = [f"--sim-rate={rate_hz}", f"--sim-image-size={image_size}x{image_size}"]
    bridges = {
        "plain": SimBridgeProcess(*args, log_path=log_dir / f"bridge_{rate_hz:g}hz_plain.log"),
        "curve": SimBridgeProcess(*args, log_path=log_dir / f"bridge_{rate_hz:g}hz_curve.log", keys=keys),
    }
    links: dict[str, ZmqLink] = {}
    try:
        for name, bridge in bridges.items():
            bridge.start()
            links[name] = _link(bridge)
            links[name].connect()
        home = {name: link.fresh_state().q.copy() for name, link in links.items()}
        rng = np.random.default_rng(0)
        period = 1.0 / rate_hz
        round_trips: dict[str, list[float]] = {name: [] for name in VARIANTS}
        transits: dict[str, list[float]] = {name: [] for name in VARIANTS}
        timeouts = dict.fromkeys(VARIANTS, 0)
        for i in range(commands + 1):
            # Alternate which variant goes first, so neither always follows the other's wake-up.
            for name in VARIANTS if i % 2 == 0 else VARIANTS[::-1]:
                link = links[name]
                # Small random moves around the start pose: always safe, always a new target.
                target = home[name] + rng.uniform(-0.02, 0.02, 6)
                start = time.perf_counter()
                seq = link.send_targets(target, 50.0)
                state = link.wait_for_command(seq, timeout_s=1.0)
                if state is None:
                    timeouts[name] += 1
                elif i > 0:  # the first command also pays ZMQ's connection warm-up
                    round_trips[name].append(time.perf_counter() - start)
                    received_wall = time.time() - (time.monotonic() - state.received)
                    transits[name].append(received_wall - state.stamp)
                # The fresh state arrives right after a bridge tick; a uniform wait of up to one period
                # makes the next command land at a uniformly random phase of the tick, as a control loop
                # that is not synchronised with the robot would.
                time.sleep(rng.uniform(0.0, period))
        hello = {"client": "benchmark", "mode": P.MODE_COMMAND, "control": True, "max_command_age_s": 1.0}
        replies: dict[str, list[float]] = {name: [] for name in VARIANTS}
        for i in range(pings):
            for name in VARIANTS if i % 2 == 0 else VARIANTS[::-1]:
                start = time.perf_counter()
                links[name].request(P.HELLO, hello, timeout_s=1.0)
                replies[name].append(time.perf_counter() - start)
    finally:
        for link in links.values():
            link.close(hold=True)
        for bridge in bridges.values():
            bridge.stop()
    out: dict = {"rate_hz": rate_hz, "control_period_ms": 1000.0 / rate_hz}
    for name in VARIANTS:
        stats = _percentiles(round_trips[name], ci=True)
        part = {
            "command_to_fresh_state": stats,
            "state_transit": _percentiles(transits[name]),
            "p50_periods": stats["p50_ms"] / (1000.0 / rate_hz),
            "p95_periods": stats["p95_ms"] / (1000.0 / rate_hz),
            "timeouts": timeouts[name],
            "request_reply": _percentiles(replies[name]),
        }
        if name == "plain":  # the plain figures at the top level, as before CURVE existed
            out.update(part)
        else:
            out["curve"] = part
    out["curve_over_plain"] = {
        f"{trip}_{q}": out["curve"][trip][f"{q}_ms"] / out[trip][f"{q}_ms"]
        for trip in ("request_reply", "state_transit", "command_to_fresh_state")
        for q in ("p50", "p99")
    }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[10.0, 15.0], help="bridge tick rates (Hz)")
    parser.add_argument("--commands", type=int, default=200, help="commands per rate and variant")
    parser.add_argument(
        "--pings", type=int, default=1000, help="request/reply round trips per rate and variant"
    )
    parser.add_argument("--image-size", type=int, default=96, help="sim camera size (both cameras)")
    parser.add_argument("--out", type=Path, default=Path("benchmark_bridge_latency.json"))
    args = parser.parse_args(argv)
    # The plain links must not pick up keys from the environment.
    for var in (P.ENV_SERVER_PUBLIC_KEY, P.ENV_CLIENT_KEY):
        os.environ.pop(var, None)
    log_dir = args.out.resolve().parent
    with tempfile.TemporaryDirectory(prefix="fbwm_bridge_keys_") as key_dir:
        keys = P.write_keys(key_dir)
        results = [
            measure(rate, args.commands, args.pings, args.image_size, log_dir, keys) for rate in args.rates
        ]

    header = (
        f"{'rate':>6} {'variant':>7} {'req p50':>8} {'req p99':>8} {'tr p50':>7} {'tr p99':>7} "
        f"{'cmd p50 [95% CI]':>22} {'cmd p99':>8} {'p50/T':>6}"
    )
    print(header)
    print("-" * len(header))
    for r in results:
        for name, part in (("plain", r), ("curve", r["curve"])):
            req, tr, cmd = part["request_reply"], part["state_transit"], part["command_to_fresh_state"]
            lo, hi = cmd["p50_ci95_ms"]
            print(
                f"{r['rate_hz']:>4.0f}Hz {name:>7} {req['p50_ms']:>6.3f}ms {req['p99_ms']:>6.2f}ms "
                f"{tr['p50_ms']:>5.2f}ms {tr['p99_ms']:>5.2f}ms "
                f"{cmd['p50_ms']:>5.1f}ms [{lo:>5.1f}, {hi:>5.1f}] {cmd['p99_ms']:>6.1f}ms {part['p50_periods']:>6.2f}"
            )
        ratio = r["curve_over_plain"]
        print(
            f"{'':>6} {'ratio':>7} {ratio['request_reply_p50']:>7.2f}x {ratio['request_reply_p99']:>7.2f}x "
            f"{ratio['state_transit_p50']:>6.2f}x {ratio['state_transit_p99']:>6.2f}x "
            f"{ratio['command_to_fresh_state_p50']:>6.2f}x {'':>15} {ratio['command_to_fresh_state_p99']:>7.2f}x"
        )
    at_15 = next((r for r in results if r["rate_hz"] == 15.0), None)
    if at_15 is not None:
        verdict = "PASS" if at_15["p50_periods"] <= 1.5 else "FAIL"
        print(f"target p50 <= 1.5 control periods at 15 Hz: {at_15['p50_periods']:.2f} -> {verdict}")
    # The target is on the two round trips; the state path alone is a part of the second, in tens of us.
    for trip in ("request_reply", "command_to_fresh_state"):
        worst = max(r["curve_over_plain"][f"{trip}_p50"] for r in results)
        verdict = "PASS" if worst <= CURVE_TARGET else "FAIL"
        print(f"target CURVE / plain p50 <= {CURVE_TARGET:.2f}, {trip}: worst {worst:.2f} -> {verdict}")
    transit = [r["curve"]["state_transit"]["p50_ms"] - r["state_transit"]["p50_ms"] for r in results]
    print(f"state path alone, CURVE - plain p50: {', '.join(f'{1000 * d:+.0f} us' for d in transit)}")
    report = {
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average": list(os.getloadavg()),
        },
        "image_size": args.image_size,
        "commands": args.commands,
        "pings": args.pings,
        "curve_target_p50_ratio": CURVE_TARGET,
        "results": results,
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
