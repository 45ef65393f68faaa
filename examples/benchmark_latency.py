"""Latency of ``select_action`` when it generates a chunk, per guidance mode, on CPU.

    python examples/benchmark_latency.py [--repeats 5] [--output outputs/benchmarks/latency.json]

Measures, side by side in one run (ratios are what count on noisy machines):
- p50/p95 of the chunk-generating ``select_action`` call for every mode in ``MODES`` (off, the paper's
  score form open-loop / feedback / feedback+beta, the step form, sample-and-rank with N = 8 and 16
  alone, over one denoised chunk and N - 1 noisy copies (``candidate_noise`` = 0.1, N = 8 and 16) and
  N = 8 with the step form; with ``--wm_ensemble_size`` K > 1 also the step form and the noisy-copy
  N = 16 on a policy with a K-member world-model ensemble, its disagreement penalised and gated), for a
  state-only and a two-camera (96x96) config, with DDPM 100
  steps and DDIM 10 steps, guidance on the last ``--guided_denoising_steps`` (10) denoising steps, and an expert
  memory of 100k latents (the bench: ``--down_dims 32 64 128 --guided_denoising_steps 3 --memory_size 6000``);
- p50/p95 of the exact nearest-neighbour search over 100k expert latents.
Targets: gradient-guided / off <= 1.25 at the bench's settings; sample-and-rank N = 16 <= 2x off;
noisy-copy proposals N = 16 <= 1.3x off; the value ranking N = 16 noisy copies <= 1.3x off, with H = 2
imagined chunks <= 2x; NN search <= 2 ms. Every ratio is against ``off`` on the one-model policy.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_fbwm.policy.configuration_fbwm import FeedbackGuidedDiffusionConfig
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

MEMORY_SIZE = 100_000
# Every mode sets every field it depends on, so the order of the modes does not matter.
_SCORE = {
    "guidance_form": "score",
    "guidance_scale": 1.0,
    "num_candidates": 1,
    "candidate_noise": 0.0,
    "action_aware_beta": 0.0,
    "energy": "ctrl",
    "value_horizon_chunks": 0,
    "value_horizon_denoising_steps": 1,
}
# Sample-and-rank over one denoised chunk and N - 1 noisy copies of it (``candidate_noise``).
_NOISY = {**_SCORE, "guidance": "feedback", "guidance_scale": 0.0, "candidate_noise": 0.1}
MODES = {
    "off": {**_SCORE, "guidance": "off"},
    "open_loop": {**_SCORE, "guidance": "open_loop"},
    "feedback": {**_SCORE, "guidance": "feedback"},
    "feedback+beta": {**_SCORE, "guidance": "feedback", "action_aware_beta": 0.5},
    "step": {**_SCORE, "guidance": "feedback", "guidance_form": "step", "guidance_step": 0.1},
    "rank N=8": {**_SCORE, "guidance": "feedback", "guidance_scale": 0.0, "num_candidates": 8},
    "rank N=16": {**_SCORE, "guidance": "feedback", "guidance_scale": 0.0, "num_candidates": 16},
    "noisy N=8": {**_NOISY, "num_candidates": 8},
    "noisy N=16": {**_NOISY, "num_candidates": 16},
    "rank N=8+step": {
        **_SCORE,
        "guidance": "feedback",
        "guidance_form": "step",
        "guidance_step": 0.1,
        "num_candidates": 8,
    },
}
# Timed on the ensemble policy (``--wm_ensemble_size``): the step form and noisy copies (step form at
# strength 0: the gate does not combine with the score form), with the disagreement penalty and gate.
_ENSEMBLE = {"disagreement_penalty": 1.0, "disagreement_gate": 2.0}
ENSEMBLE_MODES = {
    "step+ens": {**MODES["step"], **_ENSEMBLE},
    "noisy N=16+ens": {**MODES["noisy N=16"], "guidance_form": "step", "guidance_step": 0.0, **_ENSEMBLE},
}
# The learned success value (``energy=value``) ranking N - 1 noisy copies, on the one-model policy (which
# carries a value head): by V of the predicted latent, and after H = 2 imagined chunks.
VALUE_MODES = {
    "value noisy N=16": {**MODES["noisy N=16"], "energy": "value"},
    "value noisy N=16 H=2": {**MODES["noisy N=16"], "energy": "value", "value_horizon_chunks": 2},
    # The imagined chunks with the policy's own denoising steps instead of one.
    "value N=16 H=2 full": {
        **MODES["noisy N=16"],
        "energy": "value",
        "value_horizon_chunks": 2,
        "value_horizon_denoising_steps": None,
    },
}
MODES.update(VALUE_MODES)
SCHEDULERS = {"DDPM-100": ("DDPM", 100), "DDIM-10": ("DDIM", 10)}


def make_policy(
    with_cameras: bool,
    scheduler: str,
    steps: int,
    down_dims: tuple[int, ...] = (256, 512, 1024),
    memory_size: int = MEMORY_SIZE,
    guided_denoising_steps: int = 10,
    wm_ensemble_size: int = 1,
) -> FeedbackGuidedDiffusionPolicy:
    inputs = {
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (10,)),
    }
    if with_cameras:
        inputs = {
            "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
            "observation.images.head": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
            "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
        }
    config = FeedbackGuidedDiffusionConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
        horizon=16,
        n_action_steps=8,
        noise_scheduler_type=scheduler,
        num_train_timesteps=100,
        num_inference_steps=steps,
        guided_denoising_steps=guided_denoising_steps,
        down_dims=down_dims,
        wm_ensemble_size=wm_ensemble_size,
        value_head=True,
    )
    policy = FeedbackGuidedDiffusionPolicy(config).eval()
    for member in getattr(policy.world_model, "members", [policy.world_model]):
        torch.nn.init.normal_(member.delta_out.weight, std=0.1)
    dim = config.latent_dim
    policy.expert_memory.set(torch.randn(memory_size, dim), torch.rand(dim) + 0.1)
    return policy


def observation(with_cameras: bool) -> dict[str, torch.Tensor]:
    obs = {"observation.state": torch.rand(1, 7) * 2 - 1}
    if with_cameras:
        obs["observation.images.head"] = torch.rand(1, 3, 96, 96)
        obs["observation.images.wrist"] = torch.rand(1, 3, 96, 96)
    else:
        obs["observation.environment_state"] = torch.rand(1, 10) * 2 - 1
    return obs


def percentiles(samples: list[float]) -> dict[str, float]:
    values = torch.tensor(samples, dtype=torch.float64)
    return {
        "p50_ms": float(values.quantile(0.5)) * 1e3,
        "p95_ms": float(values.quantile(0.95)) * 1e3,
        "n": len(samples),
    }


def time_chunk_generation(policy, obs) -> float:
    policy.reset()  # empty action queue: the next call generates a chunk
    start = time.perf_counter()
    with torch.inference_mode():
        policy.select_action(dict(obs))
    return time.perf_counter() - start


def benchmark_select_action(
    repeats: int,
    down_dims: tuple[int, ...],
    memory_size: int,
    schedulers: list[str],
    guided_denoising_steps: int = 10,
    wm_ensemble_size: int = 1,
) -> list[dict]:
    rows = []
    for obs_name, with_cameras in (("state", False), ("2x96x96 cameras", True)):
        for sched_name in schedulers:
            scheduler, steps = SCHEDULERS[sched_name]
            policy = make_policy(
                with_cameras, scheduler, steps, down_dims, memory_size, guided_denoising_steps
            )
            modes = {mode: (policy, overrides) for mode, overrides in MODES.items()}
            if wm_ensemble_size > 1:
                ensemble = make_policy(
                    with_cameras,
                    scheduler,
                    steps,
                    down_dims,
                    memory_size,
                    guided_denoising_steps,
                    wm_ensemble_size,
                )
                modes.update({mode: (ensemble, overrides) for mode, overrides in ENSEMBLE_MODES.items()})
            obs = observation(with_cameras)
            n = repeats if steps > 10 else 4 * repeats
            samples: dict[str, list[float]] = {mode: [] for mode in modes}
            for warm_up in {id(p): p for p, _ in modes.values()}.values():
                time_chunk_generation(warm_up, obs)
            # Interleave modes round by round so drifting machine load hits every mode alike.
            for _ in range(n):
                for mode, (timed, overrides) in modes.items():
                    for key, value in overrides.items():
                        setattr(timed.config, key, value)
                    samples[mode].append(time_chunk_generation(timed, obs))
            off = percentiles(samples["off"])
            for mode in modes:
                stats = percentiles(samples[mode])
                rows.append(
                    {
                        "observations": obs_name,
                        "scheduler": sched_name,
                        "guided_denoising_steps": policy.config.guided_denoising_steps,
                        "mode": mode,
                        "wm_ensemble_size": modes[mode][0].config.wm_ensemble_size,
                        **stats,
                        "ratio_vs_off_p50": stats["p50_ms"] / off["p50_ms"],
                    }
                )
    return rows


def benchmark_nearest_neighbour(memory_size: int, repeats: int = 200) -> list[dict]:
    rows = []
    for obs_name, with_cameras in (("state", False), ("2x96x96 cameras", True)):
        memory = make_policy(with_cameras, "DDIM", 10, (32, 64, 128), memory_size).expert_memory
        for batch in (1, 8):
            query = torch.randn(batch, memory.latent_dim)
            samples = []
            for _ in range(repeats + 5):
                start = time.perf_counter()
                memory.nearest(query)
                samples.append(time.perf_counter() - start)
            rows.append(
                {
                    "observations": obs_name,
                    "memory_size": memory_size,
                    "latent_dim": memory.latent_dim,
                    "batch": batch,
                    **percentiles(samples[5:]),
                }
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed chunks per mode (x4 for DDIM-10)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/latency.json"))
    parser.add_argument("--down_dims", type=int, nargs="+", default=[256, 512, 1024], help="U-Net widths")
    parser.add_argument("--memory_size", type=int, default=MEMORY_SIZE, help="expert latents")
    parser.add_argument("--schedulers", nargs="+", default=list(SCHEDULERS), choices=list(SCHEDULERS))
    parser.add_argument(
        "--guided_denoising_steps", type=int, default=10, help="guided denoising steps (tau_g)"
    )
    parser.add_argument(
        "--wm_ensemble_size",
        type=int,
        default=1,
        help="K > 1 also times the ENSEMBLE_MODES on a K-member ensemble",
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    rows = benchmark_select_action(
        args.repeats,
        tuple(args.down_dims),
        args.memory_size,
        args.schedulers,
        args.guided_denoising_steps,
        args.wm_ensemble_size,
    )
    nn_stats = benchmark_nearest_neighbour(args.memory_size)
    print(f"{'observations':<17} {'scheduler':<9} {'mode':<20} {'p50 ms':>9} {'p95 ms':>9} {'x off':>6}")
    for row in rows:
        print(
            f"{row['observations']:<17} {row['scheduler']:<9} {row['mode']:<20} {row['p50_ms']:>9.1f} "
            f"{row['p95_ms']:>9.1f} {row['ratio_vs_off_p50']:>6.2f}"
        )
    for s in nn_stats:
        print(
            f"nearest neighbour over {s['memory_size']} latents ({s['observations']}, batch {s['batch']}): "
            f"p50 {s['p50_ms']:.3f} ms, p95 {s['p95_ms']:.3f} ms"
        )
    result = {
        "down_dims": args.down_dims,
        "guided_denoising_steps": args.guided_denoising_steps,
        "wm_ensemble_size": args.wm_ensemble_size,
        "modes": {**MODES, **(ENSEMBLE_MODES if args.wm_ensemble_size > 1 else {})},
        "machine": {
            "platform": platform.platform(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "select_action": rows,
        "nearest_neighbour": nn_stats,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
