"""Success of named guidance settings on held-out seeds, ID and OOD, on one fbwm checkpoint.

    python examples/guidance_settings.py --checkpoint <ckpt> --task r1lite_pick_place \
        [--episodes 30] [--first_seed 10000] [--ood_joint_noise_std 0.1] [--setting NAME=JSON ...] \
        [--output outputs/benchmarks/guidance_settings.json]

Every setting runs on the same seeds with the same diffusion noise (the bench's ``PolicyEvaluator``), so
the differences between rows come from the guidance. Without ``--setting`` it compares ``off``, the
shipped defaults with guidance switched on, and the same with the 0.95 OOD gate. A setting is a JSON
object of ``configure_guidance`` fields; fields it leaves out keep the checkpoint's config values.
Prints success, the gate's activation rate, the mean nearest-expert distance of the states visited
within the episodes and the world model's one-step error along the chunks each setting executed
(``wm error``; its ratio to the first setting's tells whether guidance drives the model off its data) per
setting, and writes them as JSON, with each episode's outcome and the exact
McNemar test of every setting against the first one on the same episodes.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np
import torch

from lerobot_fbwm.bench.pipeline import make_env_config, mean_mse
from lerobot_fbwm.bench.presets import OOD_JOINT_NOISE_STD, TASKS
from lerobot_fbwm.bench.stats import mcnemar_exact
from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig
from lerobot_fbwm.sim.rollouts import PolicyEvaluator

DEFAULT_SETTINGS = {
    "off": {"guidance": "off"},
    "defaults, guidance on": {"guidance": "feedback"},
    "defaults, guidance on, 0.95 gate": {"guidance": "feedback", "guidance_gate_quantile": 0.95},
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--task", choices=sorted(TASKS), default="r1lite_pick_place")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--first_seed", type=int, default=10_000, help="the bench's validation seeds")
    parser.add_argument("--batch_size", type=int, default=10)
    parser.add_argument(
        "--ood_joint_noise_std", type=float, default=OOD_JOINT_NOISE_STD, help="OOD start perturbation, rad"
    )
    parser.add_argument("--setting", action="append", default=[], metavar="NAME=JSON")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/guidance_settings.json"))
    args = parser.parse_args()

    settings = dict(DEFAULT_SETTINGS)
    if args.setting:
        settings = {}
        for entry in args.setting:
            name, _, fields = entry.partition("=")
            settings[name] = json.loads(fields)
    envs = {
        "id": make_env_config(args.task, 0.0),
        "ood": make_env_config(args.task, args.ood_joint_noise_std),
    }
    evaluator = PolicyEvaluator(args.checkpoint, envs, args.batch_size)
    # Each setting starts from the checkpoint's guidance fields, so rows do not inherit each other's.
    saved = evaluator.policy.config
    baseline = {
        f: getattr(saved, f)
        for f in ("guidance", "guidance_step", "guidance_scale", "guidance_gate_quantile")
    }
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    rows = {}
    header = f"{'setting':<40} {'ID':>6} {'OOD':>6} {'gate ID':>8} {'gate OOD':>9}"
    print(f"{header} {'visited dist. ID':>17} {'OOD':>6} {'wm error ID':>12} {'OOD':>7}")
    try:
        for name, fields in settings.items():
            row = {"fields": fields}
            for split in ("id", "ood"):
                result = evaluator.evaluate(split, seeds, {**baseline, **fields})
                row[split] = float(np.mean(result.successes))
                row[f"outcomes_{split}"] = [int(x) for x in result.successes]
                if rows:  # paired against the first setting, same seeds and noise
                    first = next(iter(rows.values()))[f"outcomes_{split}"]
                    row[f"mcnemar_vs_first_{split}"] = mcnemar_exact(row[f"outcomes_{split}"], first)
                row[f"gate_active_{split}"] = result.sampler.get("gate_active")
                # Mean nearest-expert distance of the states visited within the episodes.
                row[f"visited_distance_{split}"] = float(np.mean(result.visited_distances))
                # One-step world-model error f(z_t, A_exec) vs z_{t+1} along the executed chunks.
                row[f"wm_error_{split}"] = mean_mse(result, "one_step").get("open_loop")
            rows[name] = row
            gate = [row[f"gate_active_{s}"] for s in ("id", "ood")]
            gate_text = ["—" if g is None else f"{g:.2f}" for g in gate]
            print(
                f"{name:<40} {row['id']:>6.2f} {row['ood']:>6.2f} {gate_text[0]:>8} {gate_text[1]:>9} "
                f"{row['visited_distance_id']:>17.3f} {row['visited_distance_ood']:>6.3f} "
                f"{row['wm_error_id']:>12.4f} {row['wm_error_ood']:>7.4f}"
            )
    finally:
        evaluator.close()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "checkpoint": str(args.checkpoint),
        "task": args.task,
        "seeds": [seeds[0], seeds[-1]],
        "ood_joint_noise_std": args.ood_joint_noise_std,
        "shipped_defaults": {f: getattr(FeedbackGuidedDiffusionConfig, f, None) for f in baseline},
        "machine": {"platform": platform.platform(), "torch": torch.__version__},
        "settings": rows,
    }
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
