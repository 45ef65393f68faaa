"""``lerobot-eval`` throughput (episodes per minute): sync vs async vector envs, batch sizes 1 / 10 / 50.

    python examples/benchmark_eval_throughput.py --policy r1lite_sim:pick_place=<ckpt> \
        --policy fetch_ood:FetchPickAndPlace-v4=<ckpt> [--env_arg r1lite_sim.action_mode=delta] \
        [--guidance off] [--batch_sizes 1 10 50] [--episodes 50] [--output outputs/benchmarks/eval_throughput.json]

Each setting runs LeRobot's own evaluation (``make_env`` with ``use_async_envs``, the checkpoint's
processors, ``eval_policy_all``) on ``max(episodes, batch)`` episodes, σ = 0.1 rad starts, no video, and
guidance as the checkpoint's config says unless ``--guidance`` overrides it. Env creation (worker start-up for async envs) is timed apart
from the episodes. LeRobot turns async off for a batch of 1, so that row is run once. The settings
alternate per round (``--rounds``) so drift of a noisy machine hits all alike; the table gives medians.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch


def evaluate_once(
    env_type: str,
    task: str,
    checkpoint: str,
    batch: int,
    use_async: bool,
    episodes: int,
    env_args: dict[str, object],
    guidance: str | None,
):
    """(env start-up seconds, episode seconds, episodes, success rate) of one lerobot-eval-style run."""
    from lerobot.envs import make_env_pre_post_processors
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env
    from lerobot.policies import make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all

    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    env_cfg = EnvConfig.get_choice_class(env_type)(task=task, joint_noise_std=0.1, **env_args)
    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(checkpoint).eval()
    if guidance is not None:
        policy.configure_guidance(guidance=guidance)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    start = time.perf_counter()
    envs = make_env(env_cfg, n_envs=batch, use_async_envs=use_async)
    ready = time.perf_counter()
    n = max(episodes, batch)
    try:
        with torch.no_grad():
            info = eval_policy_all(
                envs, policy, env_pre, env_post, preprocessor, postprocessor, n, start_seed=20_000
            )
    finally:
        for group in envs.values():
            for env in group.values():
                env.close()
    done = time.perf_counter()
    return ready - start, done - ready, n, info["overall"]["pc_success"] / 100.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy",
        action="append",
        required=True,
        metavar="ENV_TYPE:TASK=CHECKPOINT",
        help="an env and the fbwm checkpoint to run on it (repeat for several envs)",
    )
    parser.add_argument(
        "--env_arg",
        action="append",
        default=[],
        metavar="ENV_TYPE.FIELD=VALUE",
        help="an env config field, e.g. r1lite_sim.action_mode=delta (the checkpoint's action mode)",
    )
    parser.add_argument("--guidance", choices=["off", "open_loop", "feedback"], default=None)
    parser.add_argument("--batch_sizes", type=int, nargs="+", default=[1, 10, 50])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--max_async_envs",
        type=int,
        default=16,
        help="skip async runs with more workers: each forkserver worker imports torch and LeRobot "
        "(~0.46 GB resident each, measured), so 50 workers exhaust a 24 GB machine",
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/eval_throughput.json"))
    args = parser.parse_args()

    env_args: dict[str, dict[str, object]] = {}
    for entry in args.env_arg:
        key, _, value = entry.partition("=")
        env_type, _, name = key.partition(".")
        try:  # numbers and booleans as JSON, anything else as a string
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value
        env_args.setdefault(env_type, {})[name] = parsed
    settings = []
    for entry in args.policy:
        env_task, _, checkpoint = entry.partition("=")
        env_type, _, task = env_task.partition(":")
        for batch in args.batch_sizes:
            for use_async in (False, True) if 1 < batch <= args.max_async_envs else (False,):
                settings.append((env_type, task, checkpoint, batch, use_async))
    runs: dict[tuple, list[tuple]] = {s: [] for s in settings}
    for _ in range(args.rounds):
        for setting in settings:
            runs[setting].append(
                evaluate_once(*setting, args.episodes, env_args.get(setting[0], {}), args.guidance)
            )

    rows = []
    print(
        f"{'env':<34} {'batch':>5} {'envs':<5} {'start-up s':>10} {'episodes':>8} {'ep/min':>8} {'success':>7}"
    )
    for (env_type, task, _, batch, use_async), results in runs.items():
        startup = statistics.median(r[0] for r in results)
        seconds = statistics.median(r[1] for r in results)
        episodes = results[0][2]
        row = {
            "env": f"{env_type}:{task}",
            "batch_size": batch,
            "vector_env": "async" if use_async else "sync",
            "startup_s": startup,
            "episodes": episodes,
            "episode_seconds": seconds,
            "episodes_per_minute": 60.0 * episodes / seconds,
            "success": statistics.median(r[3] for r in results),
        }
        rows.append(row)
        print(
            f"{row['env']:<34} {batch:>5} {row['vector_env']:<5} {startup:>10.1f} {episodes:>8} "
            f"{row['episodes_per_minute']:>8.1f} {row['success']:>7.2f}"
        )
    fastest = {}
    for row in rows:
        best = fastest.get(row["env"])
        if best is None or row["episodes_per_minute"] > best["episodes_per_minute"]:
            fastest[row["env"]] = row
    for env, row in fastest.items():
        print(f"fastest on {env}: batch {row['batch_size']}, {row['vector_env']} envs")
    report = {
        "machine": {
            "platform": platform.platform(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "args": {k: str(v) for k, v in vars(args).items()},
        "async_skipped": [b for b in args.batch_sizes if b > args.max_async_envs],
        "rows": rows,
        "fastest": {env: {k: row[k] for k in ("batch_size", "vector_env")} for env, row in fastest.items()},
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
