"""Success of the scripted experts over N seeded episodes per task, in-distribution and at sigma = 0.1.

    python examples/expert_success.py [--episodes 100] [--output expert_success.json] [--demo_style varied] \
        [--scenes wide narrow fixed]
    python examples/expert_success.py --metaworld all [--scenes mt1 fixed] --episodes 20   # MetaWorld v3 tasks

Episode ``i`` uses seed ``seed0 + i`` for both sigmas, so the two rows of a task share their scenes and
differ only in the initial-joint perturbation. ``--demo_style varied`` draws each episode's variation
from its seed (FetchPickAndPlace and the R1-Lite tasks; FetchPush has the scripted style only). Success = ``info["is_success"]`` when the episode ends
(the envs terminate on success; gymnasium's TimeLimit truncates at the task's cap). ``--metaworld`` runs
MetaWorld's scripted experts on the named v3 tasks (``all``: the 50) in each ``--scenes`` scene instead.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import lerobot_fbwm.sim.envs  # noqa: E402, F401  (registers the gym ids)
from lerobot_fbwm.sim.envs.experts import make_expert, rollout_expert  # noqa: E402
from lerobot_fbwm.sim.envs.spec import (  # noqa: E402
    FETCH_TASKS,
    METAWORLD_GYM_ID,
    R1LITE_TASKS,
    metaworld_task_descriptions,
    metaworld_task_name,
)

GYM_IDS = [t.gym_id for t in R1LITE_TASKS.values()] + [t.gym_id for t in FETCH_TASKS.values()]


def evaluate(
    gym_id: str, sigma: float, episodes: int, seed0: int, style: str = "scripted", **env_kwargs: str
) -> dict:
    env = gym.make(gym_id, joint_noise_std=sigma, **env_kwargs)
    expert = make_expert(env, style)
    start = time.perf_counter()
    results = []
    for i in range(episodes):
        expert.seed(seed0 + i)
        results.append(rollout_expert(env, expert, seed0 + i))
    elapsed = time.perf_counter() - start
    env.close()
    successes = [ok for ok, _ in results]
    steps = [n for ok, n in results if ok]
    return {
        "env": gym_id,
        **env_kwargs,
        "joint_noise_std": sigma,
        "episodes": episodes,
        "success_rate": float(np.mean(successes)),
        "failed_seeds": [seed0 + i for i, ok in enumerate(successes) if not ok],
        "demo_style": style,
        "mean_steps_to_success": float(np.mean(steps)) if steps else None,
        "std_steps_to_success": float(np.std(steps)) if steps else None,
        "max_episode_steps": env.spec.max_episode_steps,
        "sec_per_episode": elapsed / episodes,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed0", type=int, default=1000)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 0.1])
    parser.add_argument("--output", default="expert_success.json")
    parser.add_argument("--demo_style", default="scripted", choices=["scripted", "varied"])
    parser.add_argument("--metaworld", nargs="+", help="MetaWorld v3 tasks instead (all: the 50)")
    parser.add_argument(
        "--scenes",
        nargs="+",
        help="scenes: wide, narrow, fixed (default wide); MetaWorld: mt1, fixed (default mt1)",
    )
    args = parser.parse_args()
    scenes = args.scenes or (["mt1"] if args.metaworld else ["wide"])
    runs: list[tuple[str, dict]] = [
        (g, {"scene": s}) for g in GYM_IDS if args.demo_style == "scripted" or "Push" not in g for s in scenes
    ]
    if args.metaworld:
        names = sorted(metaworld_task_descriptions()) if args.metaworld == ["all"] else args.metaworld
        runs = [
            (METAWORLD_GYM_ID, {"task": metaworld_task_name(n), "scene": s}) for n in names for s in scenes
        ]
    rows = []
    print(f"{'env':38s} {'sigma':>5s} {'success':>8s} {'steps':>6s} {'s/ep':>6s}")
    for gym_id, env_kwargs in runs:
        for sigma in args.sigmas:
            row = evaluate(gym_id, sigma, args.episodes, args.seed0, args.demo_style, **env_kwargs)
            rows.append(row)
            steps = row["mean_steps_to_success"]
            name = " ".join([env_kwargs.get("task", gym_id), env_kwargs["scene"]])
            print(
                f"{name:38s} {sigma:5.2f} {row['success_rate']:8.1%} "
                f"{steps if steps is None else round(steps, 1)!s:>6s} {row['sec_per_episode']:6.3f}",
                flush=True,
            )
    with open(args.output, "w") as f:
        json.dump(rows, f, indent=1)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
