"""Round-trip latency command -> fresh state through the loopback bridge (plugin <-> ZMQ <-> bridge sim).

"Fresh" = the first state message the bridge sampled after applying that command (its ``cmd_seq``
echoes the command's ``seq``), so the number covers: plugin send, ZMQ, the bridge picking the command
up, the backend applying it (sim: the next control tick, one control period of physics + rendering),
publishing, and the plugin receiving and decoding the state. All timing on the plugin's clock.

Also measured: the bare request/reply round trip on the command channel (transport only).

    python examples/benchmark_bridge_latency.py --rates 10 15 --commands 100 --out latency.json

Target: p50 <= 1.5 control periods at 15 Hz (100 ms).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from lerobot_fbwm.robots import protocol as P
from lerobot_fbwm.robots.links import ZmqLink
from lerobot_fbwm.robots.loopback import SimBridgeProcess


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1000.0
    return {
        "n": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }


def measure(rate_hz: float, commands: int, image_size: int, log_dir: Path) -> dict:
    """One bridge at ``rate_hz``: ``commands`` commands paced at that rate, plus ``commands`` pings."""
    args = [f"--sim-rate={rate_hz}", f"--sim-image-size={image_size}x{image_size}"]
    with SimBridgeProcess(*args, log_path=log_dir / f"bridge_{rate_hz:g}hz.log") as bridge:
        link = ZmqLink(
            "127.0.0.1", bridge.state_port, bridge.cmd_port, P.MODE_COMMAND, ["head", "wrist"], 10.0, 1.0
        )
        link.connect()
        try:
            home = link.fresh_state().q.copy()
            rng = np.random.default_rng(0)
            period = 1.0 / rate_hz
            round_trips: list[float] = []
            timeouts = 0
            for i in range(commands):
                # Small random moves around the start pose: always safe, always a new target.
                target = home + rng.uniform(-0.02, 0.02, 6)
                start = time.perf_counter()
                seq = link.send_targets(target, 50.0)
                state = link.wait_for_command(seq, timeout_s=1.0)
                if state is None:
                    timeouts += 1
                else:
                    round_trips.append(time.perf_counter() - start)
                # The fresh state arrives right after a bridge tick; a uniform wait of up to one period
                # makes the next command land at a uniformly random phase of the tick, as a control loop
                # that is not synchronised with the robot would.
                time.sleep(rng.uniform(0.0, period))
                if i == 0:
                    round_trips.clear()  # the first command also pays ZMQ's connection warm-up
            pings = []
            for _ in range(commands):
                start = time.perf_counter()
                link.request(P.HELLO, {"client": "benchmark", "mode": P.MODE_COMMAND}, timeout_s=1.0)
                pings.append(time.perf_counter() - start)
        finally:
            link.close(hold=True)
    stats = _percentiles(round_trips)
    return {
        "rate_hz": rate_hz,
        "control_period_ms": 1000.0 / rate_hz,
        "command_to_fresh_state": stats,
        "p50_periods": stats["p50_ms"] / (1000.0 / rate_hz),
        "p95_periods": stats["p95_ms"] / (1000.0 / rate_hz),
        "timeouts": timeouts,
        "request_reply": _percentiles(pings),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[10.0, 15.0], help="bridge tick rates (Hz)")
    parser.add_argument("--commands", type=int, default=100)
    parser.add_argument("--image-size", type=int, default=96, help="sim camera size (both cameras)")
    parser.add_argument("--out", type=Path, default=Path("benchmark_bridge_latency.json"))
    args = parser.parse_args(argv)
    log_dir = args.out.resolve().parent
    results = [measure(rate, args.commands, args.image_size, log_dir) for rate in args.rates]

    header = f"{'rate':>6} {'period':>8} {'p50':>8} {'p95':>8} {'max':>8} {'p50/T':>6} {'p95/T':>6} {'ping p50':>9}"
    print(header)
    print("-" * len(header))
    for r in results:
        s = r["command_to_fresh_state"]
        print(
            f"{r['rate_hz']:>4.0f}Hz {r['control_period_ms']:>6.1f}ms {s['p50_ms']:>6.1f}ms {s['p95_ms']:>6.1f}ms "
            f"{s['max_ms']:>6.1f}ms {r['p50_periods']:>6.2f} {r['p95_periods']:>6.2f} "
            f"{r['request_reply']['p50_ms']:>7.2f}ms"
        )
    at_15 = next((r for r in results if r["rate_hz"] == 15.0), None)
    if at_15 is not None:
        verdict = "PASS" if at_15["p50_periods"] <= 1.5 else "FAIL"
        print(f"target p50 <= 1.5 control periods at 15 Hz: {at_15['p50_periods']:.2f} -> {verdict}")
    report = {
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
        "image_size": args.image_size,
        "results": results,
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
