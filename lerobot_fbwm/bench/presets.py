"""Tasks and presets of ``lerobot-fbwm-bench``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

# Seed ranges are disjoint: demos, rollout data, calibration, hyper-parameter validation, reported test
# episodes.
DEMO_SEED = 0
ROLLOUT_SEED = 30_000
CALIBRATION_SEED = 40_000  # the base policy's own unguided rollouts for the gate and the gain
WORLD_MODEL_DATA_SEED = 50_000  # perturbed-execution episodes (world-model-only training data)
ONLINE_SEED = 60_000  # online world modelling: the guided rollouts of each round (1000 seeds per round)
VALUE_SEED = 70_000  # the success value's training rollouts (ID starts from here, perturbed from +5000)
VALIDATION_SEED = 10_000
TEST_SEED = 20_000
OOD_JOINT_NOISE_STD = 0.1  # rad, the paper's protocol

# r1lite tasks use absolute joint targets: with delta targets the wrist's cube-yaw alignment is one
# action per episode and errors integrate (r1lite pick_place, guidance off, 20 validation episodes:
# delta 0.00 / absolute 0.05 ID at 40 demos x 2000 steps; absolute 0.05 -> 0.15 -> 0.45 ID at 2000 /
# 4000 / 6000 steps with 100 demos, batch 32).
TASKS: dict[str, dict[str, Any]] = {
    "r1lite_pick_place": {
        "type": "r1lite_sim",
        "task": "pick_place",
        "obs_type": "state",
        "action_mode": "absolute",
    },
    "r1lite_two_stage": {
        "type": "r1lite_sim",
        "task": "two_stage",
        "obs_type": "state",
        "action_mode": "absolute",
    },
    "fetch_pick_place": {"type": "fetch_ood", "task": "FetchPickAndPlace-v4", "obs_type": "state"},
    # Image preset: two 96x96 cameras + proprioception (CPU with --preset=quick, fully on a GPU).
    "r1lite_pick_place_images": {
        "type": "r1lite_sim",
        "task": "pick_place",
        "obs_type": "pixels_agent_pos",
        "action_mode": "absolute",
        "image_size": 96,
    },
    # One 96x96 close-up camera + proprioception (gripper position, fingers, velocities); no object or
    # goal state. The regime preset shrinks it to CPU size (image_size, crop).
    "fetch_pick_place_images": {
        "type": "fetch_ood",
        "task": "FetchPickAndPlace-v4",
        "obs_type": "pixels_agent_pos",
        "image_size": 96,
    },
}


# ``--task=metaworld:<name>``: any MetaWorld v3 task (``lerobot_fbwm.sim.envs.metaworld_ood``), state observations,
# MetaWorld's own object and goal sampling per episode (the env's default scene).
METAWORLD_TASK_PREFIX = "metaworld:"


def task_spec(task: str) -> dict[str, Any]:
    """The env config fields of a bench task: a ``TASKS`` entry or ``metaworld:<MetaWorld v3 task>``."""
    if task in TASKS:
        return dict(TASKS[task])
    if task.startswith(METAWORLD_TASK_PREFIX):
        from lerobot_fbwm.sim.envs.spec import metaworld_task_name

        name = metaworld_task_name(task.removeprefix(METAWORLD_TASK_PREFIX))
        return {"type": "metaworld_ood", "task": name, "obs_type": "state", "scene": "mt1"}
    raise ValueError(
        f"Unknown task {task!r}; choose one of {sorted(TASKS)} or {METAWORLD_TASK_PREFIX}<task> for a "
        f"MetaWorld v3 task (e.g. {METAWORLD_TASK_PREFIX}pick-place-v3)."
    )


def task_observations(task: str) -> str:
    """``images`` or ``state``: what a bench task's policy observes besides proprioception."""
    return "state" if task_spec(task)["obs_type"] == "state" else "images"


@dataclass
class BenchPreset:
    num_demos: int
    train_steps: int
    batch_size: int
    eval_episodes: int  # per method and setting (ID, OOD), on the test seeds
    validation_episodes: int  # per grid point, OOD, on the validation seeds
    eval_batch_size: int
    # Guidance hyper-parameter grid searched on the validation seeds: (strength, tau_g) as a product,
    # then the other fields one at a time. The strength is lambda for guidance_form=score and eta
    # (normalised action units) for guidance_form=step; the grid holds 0 (= Base) and is log-spaced up
    # to where guidance clearly hurts.
    guidance_strengths: list[float]
    guided_denoising_steps: list[int]
    feedback_gains: list[float]
    betas: list[float]
    # Rollout-data baselines (paper appendix): intermediate checkpoints, rollouts per checkpoint,
    # extra steps to fine-tune the final checkpoint on the augmented data: policy and world model
    # (Mixed / Filtered BC), world model only (Rollout-enhanced WM). None: train_steps.
    rollout_baselines: bool = True
    rollout_checkpoints: int = 3
    rollout_episodes: int = 10
    retrain_steps: int | None = None
    policy_flags: list[str] = field(default_factory=list)
    guidance_form: str = "step"
    # Unguided ID episodes of the base policy (seeds from CALIBRATION_SEED) that refit its OOD gate and
    # calibrated feedback gain (``lerobot-fbwm-calibrate --rollout_env``).
    calibration_episodes: int = 20
    # The decomposition rows (bench/studies/oracle.py): sample-and-rank over N candidates, the policy's own or one
    # sample and N - 1 copies with N(0, sigma^2) noise, ranked by the simulator's true energy or by the
    # learned one, on the first ``oracle_episodes`` test seeds of each split (None: all of them).
    oracle_candidates: int = 16
    oracle_candidate_noise: float = 0.1
    oracle_episodes: int | None = None
    # Off-manifold world-model data: this many perturbed-execution episodes (the expert's actions plus
    # N(0, sigma^2) noise, sigma = ``wm_data_noise`` in the demos' normalised action units, failures kept)
    # are appended to the demos and train the world model only (--policy.world_model_only_from_episode).
    wm_data_episodes: int = 0
    wm_data_noise: float = 0.1
    # World-model variants; each adds the learned decomposition rows (rank_wm, rank_wm_wide) with its own
    # checkpoint, as ``<row>@<variant>``. ``online``: ``online_rounds`` rounds of ``online_episodes``
    # guided rollouts (rank_wm_wide's guidance; half ID, half OOD) and ``online_steps`` of frozen-policy
    # world-model fine-tuning on them (scripts/online_wm.py). ``ensemble``: a world model of
    # ``ensemble_members`` members trained from scratch for ``ensemble_steps`` (None: train_steps) with
    # the policy frozen, ranked with ``ensemble_penalty`` (lambda_U) and ``ensemble_gate`` (kappa).
    online_rounds: int = 0
    online_episodes: int = 40
    online_steps: int = 1000
    ensemble_members: int = 0
    ensemble_steps: int | None = None
    ensemble_penalty: float = 1.0
    ensemble_gate: float | None = None
    # The Monte-Carlo lookahead oracle rows (bench/studies/oracle.py): ``mc_rows`` of ``oracle.MC_ROWS`` on the
    # first ``mc_episodes`` test seeds of each split (None: the oracle's), ``mc_draws`` noise draws per
    # candidate, continuations to the episode's end or ``mc_horizon_chunks`` chunks; ``mc_oracle=False``
    # leaves them out.
    mc_oracle: bool = True
    mc_rows: list[str] = field(default_factory=lambda: ["rank_mc_oracle", "rank_mc_oracle_wide"])
    mc_episodes: int | None = None
    mc_draws: int = 1
    mc_horizon_chunks: int | None = None
    # The learned success value (bench/studies/value_rows.py): ``value_episodes`` unguided rollouts per split of
    # starts (0: no value stages), ``value_steps`` of value-only training per variant, and the rollout
    # baselines retrained on the same rollouts (``value_baselines``).
    value_episodes: int = 0
    value_steps: int = 1000
    value_baselines: bool = True
    # Which of value_rows.VALUE_VARIANTS (the starts the value's rollouts saw) train a value and get rows.
    value_variants: list[str] = field(default_factory=lambda: ["id", "mixed"])
    # Demo style of the expert demos: "scripted" (deterministic) or "varied" (what a proficient human
    # teleoperator varies, seeded per episode; sim/envs/experts.py).
    demo_style: str = "scripted"
    # Camera size of image tasks (None: the task's own); state tasks ignore it.
    image_size: int | None = None
    # lerobot-train --policy.* flags added on image tasks only (the vision encoder's size).
    image_policy_flags: list[str] = field(default_factory=list)
    # lerobot-train --seed of every training run (model initialisation, data order); None: lerobot-train's
    # default (1000). ``--train_seeds`` sets it per seed directory.
    train_seed: int | None = None
    # The scene of every env the bench makes (sim/envs/spec.py SCENES: wide, narrow, fixed) and the OOD split's
    # initial-joint sigma (rad; the paper's 0.1).
    scene: str | None = None  # None: the task's default (wide; MetaWorld: mt1)
    ood_joint_noise_std: float = OOD_JOINT_NOISE_STD
    # Steps per policy episode (evaluation, tuning, calibration, rollouts, oracle and value rows; None: the
    # task's own cap). The expert demos keep the task's cap, so a shorter one is for smoke runs and tests:
    # a few-step policy never succeeds, so each of its episodes runs to the cap.
    episode_length: int | None = None
    # Expert retrievals besides the policy's own (--policy.expert_retrieval, default latent) whose
    # decomposition rows the run adds as ``<row>@<retrieval>`` on the same checkpoint with Ours' settings,
    # with the retrieved frame's goal error along Base's OOD rollouts per retrieval (bench/studies/retrieval.py).
    oracle_retrievals: list[str] = field(default_factory=list)

    def with_overrides(self, **overrides: Any) -> BenchPreset:
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})


# A CPU-sized diffusion policy: 10 DDIM steps at inference, a small U-Net, and the U-Net predicting the
# clean chunk (x0) instead of the noise. The scripted experts are deterministic, so the demo action
# distribution is unimodal and x0-prediction learns it as a regression from the first steps; at this
# budget epsilon-prediction's chunks miss the grasp and the pad. Measured (40 demos x 2000 steps,
# batch 32, guidance off, validation seeds 10000-10019, ID / OOD): r1lite pick_place (absolute)
# epsilon 0.05 / 0.10, sample 0.65 / 0.45; FetchPickAndPlace epsilon 0.05 / 0.05, sample 0.45 / 0.25.
CPU_POLICY_FLAGS = [
    "--policy.prediction_type=sample",
    "--policy.horizon=16",
    "--policy.n_obs_steps=2",
    "--policy.n_action_steps=8",
    "--policy.drop_n_last_frames=7",
    "--policy.down_dims=[32,64,128]",
    "--policy.kernel_size=3",
    "--policy.diffusion_step_embed_dim=64",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_train_timesteps=100",
    "--policy.num_inference_steps=10",
    "--policy.optimizer_lr=3e-4",
    "--policy.scheduler_warmup_steps=100",
    "--policy.wm_dim=64",
    "--policy.wm_heads=4",
    "--policy.wm_depth=2",
]

# The paper's regime on CPU: 40 varied demos (the paper trains on 20 % of Robomimic's 200 proficient-human
# demos) and every method row. Image tasks run at CPU size: one 64 px camera, a 56 px random crop and
# LeRobot's ResNet-18 (fbwm's defaults: no pretrained weights, group norm); 96 px with two cameras costs
# 3.6-3.9 s per step.
REGIME_IMAGE_FLAGS = ["--policy.crop_shape=[56,56]"]

PRESETS: dict[str, BenchPreset] = {
    # Quick: the main job, sized to a quarter of an hour on 2 cores. 100 demos, because training is bound by
    # the data, not the steps; 3000 steps, because training is most of the job's time.
    "quick": BenchPreset(
        num_demos=100,
        train_steps=3000,
        batch_size=32,
        eval_episodes=20,
        validation_episodes=10,
        eval_batch_size=10,
        # 0.01 is the step the full preset's validation picks on every task; without it the quick tuning
        # (10 episodes) chose 0.03-0.3 and the guided rows fell to 0.15-0.55 ID against Base's 0.90
        # (with it: 0.90-0.95 ID, 0.60-0.70 OOD; fresh clone, 2 cores).
        guidance_strengths=[0.0, 0.01, 0.03, 0.1, 0.3],
        guided_denoising_steps=[3],
        feedback_gains=[0.5],
        betas=[0.5],
        rollout_baselines=False,
        policy_flags=CPU_POLICY_FLAGS,
        # The oracle rows (decomposition and Monte-Carlo) on the first 8 test seeds of each split, one batch:
        # with 16 candidates per decision they cost more per episode than all the method rows together.
        oracle_episodes=8,
        # The Monte-Carlo row of the policy's own samples only (the headroom a learned scorer can reach):
        # each row plays every candidate out to the episode's end, mostly simulator time (61 % in mj_step),
        # nearly whatever the number of episodes (4: 119 / 161 s ID / OOD, 8: 143 / 136 s), and the second
        # row took the job past a quarter of an hour (965 s, fresh clone, 2 cores).
        mc_rows=["rank_mc_oracle"],
    ),
    "full": BenchPreset(
        num_demos=100,
        train_steps=8000,
        batch_size=64,
        eval_episodes=100,
        validation_episodes=50,
        # Sync envs, one batch per 50 episodes: lerobot-eval on r1lite pick_place ran 114 / 138 / 260
        # episodes/min at batch 1 / 10 / 50 (sync); async at batch 10 ran 180/min after a 42 s worker
        # start-up, and 50 async workers (~0.46 GB each) exhaust a 24 GB machine
        # (examples/benchmark_eval_throughput.py, 2 cores).
        eval_batch_size=50,
        guidance_strengths=[0.0, 0.01, 0.03, 0.1, 0.3, 1.0],
        guided_denoising_steps=[3, 10],
        feedback_gains=[0.3, 0.8],
        betas=[0.25, 0.75],
        rollout_baselines=True,
        rollout_checkpoints=3,
        rollout_episodes=20,
        retrain_steps=2000,
        policy_flags=CPU_POLICY_FLAGS,
        calibration_episodes=50,
    ),
    "regime": BenchPreset(
        num_demos=40,
        demo_style="varied",
        train_steps=4000,
        batch_size=32,
        eval_episodes=100,
        validation_episodes=20,
        eval_batch_size=50,
        guidance_strengths=[0.0, 0.01, 0.03, 0.1, 0.3],
        guided_denoising_steps=[3],
        feedback_gains=[0.5],
        betas=[0.5],
        rollout_baselines=True,
        rollout_checkpoints=2,
        rollout_episodes=20,
        retrain_steps=1000,
        policy_flags=CPU_POLICY_FLAGS,
        oracle_candidate_noise=0.2,
        value_episodes=100,
        image_size=64,
        image_policy_flags=REGIME_IMAGE_FLAGS,
    ),
}
