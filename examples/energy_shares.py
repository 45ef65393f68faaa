"""Which latent dims the nearest-expert search and the guidance energy see: each dim group's share.

    python examples/energy_shares.py --policy_path <ckpt> --dataset_repo_id local/demos --dataset_root <dir> \
        --env_type r1lite_sim --env_task pick_place [--env_arg action_mode=delta] [--frames 500] \
        [--starts 50] [--output outputs/benchmarks/energy_shares.json]

The latent is z = [normalised state, camera keypoints, normalised environment state]; its dims are
grouped by their feature names (joints, gripper, end effector, object, goal, stage, camera). For query
latents, the squared distance to the nearest expert latent, sum_d (z_d - z*_d)^2, and the guidance
energy's weighted form, sum_d w_d (z_d - z*_d)^2 (w: the checkpoint's action-aware weights at its
beta), are split into the groups' shares. Queries: ID, demo frames against the memory without their own
episode (leave one episode out); OOD, the first observations of perturbed starts (sigma = 0.1 rad by
default) against the whole memory. Also printed: each group's demo std and mean weight.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

GROUP_KEYWORDS = (  # first match wins
    ("gripper", ("gripper", "finger")),
    ("joints", ("joint",)),
    ("end effector", ("grip_",)),
    ("object", ("cube", "object")),
    ("goal", ("pad", "goal")),
    ("stage", ("stage",)),
)


def latent_groups(policy, meta) -> list[str]:
    """The group of every latent dim, in the order of FeedbackGuidedDiffusionPolicy.encode_frames."""

    def name_groups(key: str) -> list[str]:
        names = meta.features[key].get("names") or []
        if isinstance(names, dict):  # LeRobot may store {"axes": [...]}
            names = next(iter(names.values()))
        groups = []
        for name in names:
            group = next((g for g, words in GROUP_KEYWORDS if any(w in name for w in words)), "other")
            groups.append(group)
        return groups

    cfg = policy.config
    groups = name_groups("observation.state")
    groups += ["camera"] * (len(cfg.image_features) * 2 * cfg.spatial_softmax_num_keypoints)
    if cfg.env_state_feature:
        groups += name_groups("observation.environment_state")
    if len(groups) != cfg.latent_dim:
        raise ValueError(f"{len(groups)} named dims for a {cfg.latent_dim}-dim latent")
    return groups


def perturbed_start_latents(
    policy, preprocessor, env_type: str, task: str, env_args: dict, starts: int, std: float
):
    from lerobot.envs import make_env_pre_post_processors
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.utils import preprocess_observation

    env_cfg = EnvConfig.get_choice_class(env_type)(task=task, joint_noise_std=std, **env_args)
    env_pre, _ = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    vec_env = env_cfg.create_envs(n_envs=starts)[env_type][0]
    try:
        observation, _ = vec_env.reset(seed=list(range(20_000, 20_000 + starts)))
    finally:
        vec_env.close()
    batch = preprocessor(env_pre(preprocess_observation(observation)))
    frames = {k: v[:, None] for k, v in batch.items() if k in policy.config.input_features}
    with torch.no_grad():
        return policy.encode_frames(frames)[:, 0]


def shares(queries: torch.Tensor, nearest: torch.Tensor, weights: torch.Tensor, groups: list[str]) -> dict:
    squared = (queries - nearest) ** 2
    out = {}
    for name, per_dim in (("nearest_neighbour", squared), ("energy", weights * squared)):
        total = per_dim.sum(-1).clamp(min=1e-12)
        out[name] = {
            g: float((per_dim[:, [i for i, x in enumerate(groups) if x == g]].sum(-1) / total).mean())
            for g in dict.fromkeys(groups)
        }
    return out


def main() -> None:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies import make_pre_post_processors

    from lerobot_fbwm.policy.calibration import encode_demonstrations, open_demo_dataset
    from lerobot_fbwm.policy.controllability import action_aware_weights
    from lerobot_fbwm.policy.modeling_fbwm import FeedbackGuidedDiffusionPolicy

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy_path", required=True)
    parser.add_argument("--dataset_repo_id", required=True)
    parser.add_argument("--dataset_root", default=None)
    parser.add_argument("--env_type", required=True)
    parser.add_argument("--env_task", required=True)
    parser.add_argument("--env_arg", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--frames", type=int, default=500, help="ID query frames (uniformly spaced)")
    parser.add_argument("--starts", type=int, default=50, help="OOD perturbed starts")
    parser.add_argument("--joint_noise_std", type=float, default=0.1)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/energy_shares.json"))
    args = parser.parse_args()
    env_args = {}
    for entry in args.env_arg:
        key, _, value = entry.partition("=")
        try:
            env_args[key] = json.loads(value)
        except json.JSONDecodeError:
            env_args[key] = value

    policy = FeedbackGuidedDiffusionPolicy.from_pretrained(args.policy_path).eval()
    preprocessor, _ = make_pre_post_processors(policy.config, pretrained_path=args.policy_path)
    meta = LeRobotDatasetMetadata(args.dataset_repo_id, root=args.dataset_root)
    groups = latent_groups(policy, meta)
    dataset = open_demo_dataset(args.dataset_repo_id, args.dataset_root, policy.config.n_action_steps)
    latents, _, _, episodes = encode_demonstrations(policy, dataset, preprocessor, batch_size=256)
    weights = action_aware_weights(policy.expert_memory.controllability, policy.config.action_aware_beta)

    # ID: demo frames against the demos of the other episodes.
    picks = torch.linspace(0, len(latents) - 1, min(args.frames, len(latents))).round().long()
    distances = torch.cdist(latents[picks], latents) ** 2
    distances[episodes[picks][:, None] == episodes[None, :]] = float("inf")
    id_shares = shares(latents[picks], latents[distances.argmin(-1)], weights, groups)
    # OOD: perturbed starts against the checkpoint's expert memory.
    starts = perturbed_start_latents(
        policy, preprocessor, args.env_type, args.env_task, env_args, args.starts, args.joint_noise_std
    )
    _, nearest = policy.expert_memory.nearest(starts)
    ood_shares = shares(starts, nearest, weights, groups)

    table = {}
    print(
        f"{'group':<13} {'dims':>4} {'demo std':>8} {'weight':>6}   NN share ID / OOD   energy share ID / OOD"
    )
    for group in dict.fromkeys(groups):
        dims = [i for i, g in enumerate(groups) if g == group]
        row = {
            "dims": len(dims),
            "demo_std": float(latents[:, dims].std(0).mean()),
            "mean_weight": float(weights[dims].mean()),
            "nearest_neighbour_share": {
                "id": id_shares["nearest_neighbour"][group],
                "ood": ood_shares["nearest_neighbour"][group],
            },
            "energy_share": {"id": id_shares["energy"][group], "ood": ood_shares["energy"][group]},
        }
        table[group] = row
        nn, en = row["nearest_neighbour_share"], row["energy_share"]
        print(
            f"{group:<13} {len(dims):>4} {row['demo_std']:>8.3f} {row['mean_weight']:>6.3f}"
            f"   {nn['id']:>8.2f} / {nn['ood']:<8.2f}   {en['id']:>8.2f} / {en['ood']:<8.2f}"
        )
    report = {
        "policy_path": args.policy_path,
        "env": {
            "type": args.env_type,
            "task": args.env_task,
            **env_args,
            "joint_noise_std": args.joint_noise_std,
        },
        "action_aware_beta": policy.config.action_aware_beta,
        "id_frames": len(picks),
        "ood_starts": len(starts),
        "groups": table,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
