"""``lerobot-train`` step time of ``--policy.type=diffusion`` against ``--policy.type=fbwm``.

    python examples/benchmark_training.py [--steps 150] [--rounds 2] [--output outputs/benchmarks/training.json]

Both policies train in this one process, on the same scripted-expert dataset (r1lite pick_place demos,
collected first into a temporary folder), with the same flags (the bench's CPU policy), alternating
diffusion, fbwm, diffusion, fbwm, ... so that drift of a noisy machine hits both alike. Each run is a
real ``lerobot-train`` (LeRobot's parser, dataset, processors, optimizer, accelerator); its
``update_policy`` is wrapped to time the optimisation step, and the loop's wall clock gives the step
time including data loading. The first ``--warmup`` steps of every run are left out. Also printed: a
breakdown of one fbwm training step into its parts (``--breakdown``), timed in place.
Target: fbwm step time <= 1.15x diffusion's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest.mock import patch

import torch


def collect_demos(root: Path, episodes: int) -> Path:
    from lerobot_fbwm.sim.collection import collect
    from lerobot_fbwm.sim.envs.configs import R1LiteSimEnvConfig

    collect(R1LiteSimEnvConfig(task="pick_place"), episodes, "local/bench_train", root, progress=False)
    return root


def policy_flags(policy_type: str) -> list[str]:
    from lerobot_fbwm.bench.presets import CPU_POLICY_FLAGS

    # The world-model flags exist on fbwm only; everything else is the same for both.
    return [f for f in CPU_POLICY_FLAGS if policy_type == "fbwm" or not f.startswith("--policy.wm_")]


def run_training(
    policy_type: str, data: Path, output: Path, steps: int, batch_size: int, num_workers: int = 0
) -> tuple[list[float], list[float]]:
    """One lerobot-train run; per-step (update seconds, loop seconds)."""
    from lerobot.scripts import lerobot_train

    update_times: list[float] = []
    loop_marks: list[float] = []
    original = lerobot_train.update_policy

    def timed_update_policy(*args, **kwargs):
        loop_marks.append(time.perf_counter())
        start = time.perf_counter()
        result = original(*args, **kwargs)
        update_times.append(time.perf_counter() - start)
        return result

    argv = [
        "lerobot-train",
        f"--policy.type={policy_type}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        *policy_flags(policy_type),
        "--dataset.repo_id=local/bench_train",
        f"--dataset.root={data}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--save_checkpoint=false",
        f"--log_freq={steps}",
        f"--num_workers={num_workers}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={output}",
    ]
    with patch.object(sys, "argv", argv), patch.object(lerobot_train, "update_policy", timed_update_policy):
        lerobot_train.main()
    loop = [b - a for a, b in zip(loop_marks, loop_marks[1:], strict=False)]
    return update_times, loop


def breakdown(data: Path, batch_size: int, repeats: int) -> dict[str, float]:
    """Median seconds of each part of one fbwm training step (forward parts, backward, optimizer)."""
    from lerobot.configs import FeatureType
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig
    from lerobot_fbwm.policy.processor_fbwm import make_fbwm_pre_post_processors

    meta = LeRobotDatasetMetadata("local/bench_train", root=data)
    features = dataset_to_policy_features(meta.features)
    flags = {}
    for flag in policy_flags("fbwm"):
        name, value = flag.removeprefix("--policy.").split("=")
        flags[name] = json.loads(value) if value[0] in "[0123456789" else value
    config = FeedbackGuidedDiffusionConfig(
        device="cpu",
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        memory_on_save=False,
        **flags,
    )
    dataset = LeRobotDataset(
        "local/bench_train", root=data, delta_timestamps=resolve_delta_timestamps(config, meta)
    )
    policy = make_policy(config, ds_meta=meta)
    policy.train()
    preprocessor, _ = make_fbwm_pre_post_processors(config, meta.stats)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    epochs = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True)
    loader = (batch for _ in itertools.count() for batch in epochs)  # fresh batches, epoch after epoch
    times: dict[str, list[float]] = {}

    def timed(name: str, fn):
        start = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(time.perf_counter() - start)
        return out

    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    for _ in range(repeats):
        raw = timed("data loading (1 batch)", lambda: next(loader))
        batch = timed("preprocessor", lambda raw=raw: preprocessor(raw))
        n_obs = config.n_obs_steps
        policy_batch = {k: (v[:, :n_obs] if k.startswith("observation.") else v) for k, v in batch.items()}
        dp_loss, _ = timed(
            "U-Net forward (dp_loss)", lambda pb=policy_batch: DiffusionPolicy.forward(policy, pb)
        )
        wm_loss = timed(
            "world model forward (encode + predict)",
            lambda b=batch: policy._world_model_loss(b),
        )
        optimizer.zero_grad()
        timed("backward (U-Net + world model)", lambda d=dp_loss, w=wm_loss: (d + w).backward())
        timed("optimizer step", optimizer.step)
        whole = timed("whole forward (policy.forward)", lambda b=batch: policy.forward(b))
        del whole
    return {name: statistics.median(values[1:] or values) for name, values in times.items()}


def print_training_table(summary: dict, ratio: dict, batch_size: int, num_workers: int) -> None:
    print(
        f"\nlerobot-train on {torch.get_num_threads()} CPU threads, {num_workers} loader workers, "
        f"batch {batch_size}, median per step"
    )
    print(f"{'policy':<10} {'update (s)':>11} {'step incl. data (s)':>20}")
    for name, values in summary.items():
        print(f"{name:<10} {values['update_s']:>11.4f} {values['step_s']:>20.4f}")
    print(f"{'fbwm/diff':<10} {ratio['update_s']:>11.3f} {ratio['step_s']:>20.3f}   (target <= 1.15)")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=150, help="training steps per run")
    parser.add_argument("--warmup", type=int, default=20, help="first steps of each run left out")
    parser.add_argument("--rounds", type=int, default=2, help="diffusion/fbwm pairs, alternating")
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--episodes", type=int, default=10, help="demo episodes in the dataset")
    parser.add_argument("--breakdown", type=int, default=20, help="fbwm steps timed part by part (0: skip)")
    parser.add_argument("--num_workers", type=int, default=0, help="lerobot-train data loader workers")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/training.json"))
    args = parser.parse_args()
    if args.steps <= args.warmup + 1:
        parser.error("--steps must exceed --warmup + 1")

    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        data = collect_demos(Path(tmp) / "demos", args.episodes)
        runs: dict[str, dict[str, list[float]]] = {"diffusion": {}, "fbwm": {}}
        for round_index in range(args.rounds):
            for policy_type in ("diffusion", "fbwm"):
                update, loop = run_training(
                    policy_type,
                    data,
                    Path(tmp) / f"{policy_type}_{round_index}",
                    args.steps,
                    args.batch_size,
                    args.num_workers,
                )
                runs[policy_type].setdefault("update_s", []).extend(update[args.warmup :])
                runs[policy_type].setdefault("step_s", []).extend(loop[args.warmup :])
        summary = {
            name: {key: statistics.median(values) for key, values in run.items()}
            for name, run in runs.items()
        }
        ratio = {key: summary["fbwm"][key] / summary["diffusion"][key] for key in ("update_s", "step_s")}
        print_training_table(summary, ratio, args.batch_size, args.num_workers)
        parts = breakdown(data, args.batch_size, args.breakdown) if args.breakdown else {}

    if parts:
        print("\nfbwm step, part by part (median s)")
        for name, seconds in parts.items():
            print(f"  {name:<40} {seconds:.4f}")
    report = {
        "platform": platform.platform(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "args": {k: str(v) for k, v in vars(args).items()},
        "median_s": summary,
        "ratio_fbwm_over_diffusion": ratio,
        "target_ratio": 1.15,
        "fbwm_breakdown_s": parts,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
