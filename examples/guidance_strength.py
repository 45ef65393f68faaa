"""What guidance does to an action: mean |dA| and energy of the executed chunk against strength.

    python examples/guidance_strength.py --policy_path=outputs/bench/.../pretrained_model \\
        --dataset_repo_id=local/demos --dataset_root=outputs/bench/.../demos [--frames 32]

For ``frames`` demo observations (uniformly spaced over the dataset), every form (the paper's ``score``
form, strength lambda; the ``step`` form, strength eta) and every strength: the first chunk of a fresh
episode with the same noise as ``off``. Reports mean |guided - off| over the executed chunk, in
normalised and in physical action units, the executed chunk's energy E_ctrl (the feedback-corrected
prediction, e_0 = 0 on a fresh episode), and the sampler diagnostics. A form is a usable lever where
|dA| grows with strength and the energy falls. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import ACTION

from lerobot_fbwm.policy.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

STRENGTHS = {"score": [0.5, 4.0, 50.0, 500.0], "step": [0.01, 0.03, 0.1, 0.3, 1.0]}


def load_frames(policy: FeedbackGuidedDiffusionPolicy, repo_id: str, root: str | None, frames: int):
    """``frames`` demo observations with their n_obs_steps history, raw (unnormalised)."""
    cfg = policy.config
    dataset = LeRobotDataset(repo_id, root=root)
    fps = dataset.fps
    history = [i / fps for i in range(1 - cfg.n_obs_steps, 1)]
    dataset = LeRobotDataset(
        repo_id, root=root, delta_timestamps={key: history for key in cfg.input_features}
    )
    indices = torch.linspace(0, len(dataset) - 1, frames).round().long().tolist()
    items = [dataset[i] for i in indices]
    return {key: torch.stack([item[key] for item in items]) for key in cfg.input_features}


def first_chunks(policy, cond: torch.Tensor, noise: torch.Tensor, fields: dict) -> tuple[torch.Tensor, dict]:
    for key, value in fields.items():
        setattr(policy.config, key, value)
    policy.reset()
    policy.guide.diagnostics.clear()
    with torch.inference_mode():
        actions = policy.diffusion.conditional_sample(len(cond), cond, noise=noise.clone())
    guide = policy.guide
    return guide.executed_chunk(actions), {
        "energy": float(guide.last_chunk_energy.mean()),
        **guide.diagnostics.pop(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy_path", required=True)
    parser.add_argument("--dataset_repo_id", required=True)
    parser.add_argument("--dataset_root", default=None)
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--guided_denoising_steps", type=int, nargs="+", default=[3, 10])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/guidance_strength.json"))
    args = parser.parse_args()

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(args.policy_path).eval()
    policy.record_evaluation()  # the executed chunk's energy is an evaluation-only record
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    raw = load_frames(policy, args.dataset_repo_id, args.dataset_root, args.frames)
    batch = preprocessor(dict(raw))
    frames = {k: batch[k] for k in policy.config.input_features}
    with torch.no_grad():
        cond = policy.encode_frames(frames).reshape(args.frames, -1)
    action_stats = None  # the normaliser step's stats, for physical units
    for step in preprocessor.steps:
        stats = getattr(step, "stats", None)
        if stats and ACTION in stats:
            action_stats = stats[ACTION]
    half_range = None
    if action_stats is not None and "max" in action_stats:
        half_range = (torch.as_tensor(action_stats["max"]) - torch.as_tensor(action_stats["min"])).float() / 2

    cfg = policy.config
    shape = (args.frames, cfg.horizon, cfg.action_feature.shape[0])
    noise = torch.randn(shape, generator=torch.Generator().manual_seed(args.seed))
    base = {"guidance_gate_quantile": None, "num_candidates": 1, "guidance_scale": 0.0, "guidance_step": 0.0}
    off, off_stats = first_chunks(policy, cond, noise, {**base, "guidance": "off"})
    # The off chunk's energy with the same prediction the guided methods use.
    _, off_energy = first_chunks(policy, cond, noise, {**base, "guidance": "feedback"})
    rows = []
    for tau in args.guided_denoising_steps:
        if tau > cfg.resolved_num_inference_steps:
            continue
        for form, strengths in STRENGTHS.items():
            for strength in strengths:
                fields = {
                    **base,
                    "guidance": "feedback",
                    "guidance_form": form,
                    "guided_denoising_steps": tau,
                }
                fields[STRENGTH_FIELD[form]] = strength
                guided, stats = first_chunks(policy, cond, noise, fields)
                change = (guided - off).abs()
                rows.append(
                    {
                        "form": form,
                        "strength": strength,
                        "guided_denoising_steps": tau,
                        "mean_abs_change": float(change.mean()),
                        "mean_abs_change_physical": None
                        if half_range is None
                        else float((change * half_range).mean()),
                        "energy_off": off_energy["energy"],
                        **stats,
                        "energy_ratio": stats["energy"] / off_energy["energy"],
                    }
                )
    print(f"{args.frames} demo frames, same noise; energy off = {off_energy['energy']:.4f}")
    print(
        f"{'form':<6} {'strength':>8} {'tau_g':>5} {'|dA|':>7} {'|dA| phys':>9} {'energy':>8} {'x off':>6} {'clip':>5}"
    )
    for r in rows:
        phys = "-" if r["mean_abs_change_physical"] is None else f"{r['mean_abs_change_physical']:.4f}"
        clip = "-" if r["clip_fraction"] is None else f"{r['clip_fraction']:.2f}"
        print(
            f"{r['form']:<6} {r['strength']:>8g} {r['guided_denoising_steps']:>5} {r['mean_abs_change']:>7.3f} "
            f"{phys:>9} {r['energy']:>8.4f} {r['energy_ratio']:>6.2f} {clip:>5}"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(
        json.dumps(
            {"policy_path": str(args.policy_path), "frames": args.frames, "off": off_energy, "rows": rows},
            indent=2,
        )
    )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
