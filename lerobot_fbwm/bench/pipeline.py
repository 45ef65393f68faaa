"""The benchmark pipeline: demos -> train -> (rollout baselines) -> tune -> evaluate -> report.

Every stage writes ``stages/<name>.json`` in the output directory when it finishes; a re-run skips
finished stages, so an interrupted benchmark resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import platform
import shutil
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any
from unittest.mock import patch

import numpy as np
import torch

from lerobot_fbwm.bench.evaluate import (
    METHOD_GUIDANCE,
    TRAJECTORY_PREDICTIONS,
    EpisodeBatchResult,
    PolicyEvaluator,
)
from lerobot_fbwm.bench.presets import (
    DEMO_SEED,
    OOD_JOINT_NOISE_STD,
    ROLLOUT_SEED,
    TASKS,
    TEST_SEED,
    VALIDATION_SEED,
    BenchPreset,
)
from lerobot_fbwm.bench.report import METHOD_LABELS
from lerobot_fbwm.bench.stats import mse_reduction, residual_bound, success_summary

logger = logging.getLogger(__name__)

# Guided method -> the guidance fields tuned for it; (strength, tau_g) first, searched as a grid.
# "strength" is the field of the preset's guidance_form (STRENGTH_FIELD).
TUNED_FIELDS = {
    "std_guidance": ("strength", "guidance_steps"),
    "feedback_wm": ("strength", "guidance_steps", "feedback_gain"),
    "ours": ("strength", "guidance_steps", "feedback_gain", "action_aware_beta"),
}
STRENGTH_FIELD = {"score": "guidance_scale", "step": "guidance_step"}
# Methods run with another method's tuned settings: Rollout guidance is Std. guidance on another world
# model; unguided methods only use L, for the observer that measures the latent MSE along their rollouts.
TUNING_SOURCE = {
    "base": "ours",
    "mixed_bc": "ours",
    "filtered_bc": "ours",
    "rollout_guidance": "std_guidance",
}


def make_env_config(task: str, joint_noise_std: float):
    from lerobot.envs.configs import EnvConfig

    spec = dict(TASKS[task])
    env_cls = EnvConfig.get_choice_class(spec.pop("type"))
    return env_cls(**spec, joint_noise_std=joint_noise_std)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("torch", "lerobot", "mujoco", "gymnasium", "gymnasium-robotics", "lerobot_policy_fbwm"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


class StageRunner:
    """Runs named stages once; results are cached as JSON so re-runs resume."""

    def __init__(self, output_dir: Path, total: int):
        self.dir = output_dir / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log_path = output_dir / "stage_log.txt"
        self.total = total
        self.count = 0
        self.durations: dict[str, float] = {}

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        self.count += 1
        path = self.dir / f"{name}.json"
        prefix = f"[stage {self.count}/{self.total}] {name}"
        if path.exists():
            record = json.loads(path.read_text())
            self._log(f"{prefix}: done earlier, skipped")
        else:
            self._log(f"{prefix}: running")
            start = time.perf_counter()
            result = fn()
            record = {"result": result, "seconds": time.perf_counter() - start}
            path.write_text(json.dumps(record))
            self._log(f"{prefix}: finished in {record['seconds']:.1f} s")
        self.durations[name] = record["seconds"]
        return record["result"]

    def _log(self, line: str) -> None:
        stamped = f"{time.strftime('%H:%M:%S')} {line}"
        print(stamped, flush=True)
        with self.log_path.open("a") as handle:
            handle.write(stamped + "\n")


def train_policy(
    dataset: tuple[str, Path], output_dir: Path, steps: int, preset: BenchPreset, extra: list[str] = ()
) -> Path:
    """One ``lerobot-train --policy.type=fbwm`` run, in process (plugin discovery included)."""
    from lerobot.scripts import lerobot_train

    if output_dir.exists():  # a run interrupted before its stage finished: lerobot-train refuses to reuse it
        shutil.rmtree(output_dir)
    # Intermediate checkpoints feed the rollout-data baselines (also when those run in a later resume).
    save_freq = max(1, steps // max(1, preset.rollout_checkpoints))
    argv = [
        "lerobot-train",
        "--policy.type=fbwm",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        *preset.policy_flags,
        f"--dataset.repo_id={dataset[0]}",
        f"--dataset.root={dataset[1]}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={preset.batch_size}",
        f"--save_freq={save_freq}",
        f"--log_freq={max(1, steps // 10)}",
        # One loader worker overlaps data loading with compute on a 2-core machine; tiny runs skip its start-up.
        f"--num_workers={1 if steps >= 500 else 0}",
        "--env_eval_freq=0",
        "--wandb.enable=false",
        f"--output_dir={output_dir}",
        *extra,
    ]
    with patch.object(sys, "argv", argv):
        lerobot_train.main()
    return output_dir / "checkpoints" / "last" / "pretrained_model"


def calibrate_on_demos(checkpoint: str, demos: dict[str, Any]) -> str:
    """``lerobot-fbwm-calibrate`` in process: the checkpoint's expert memory from the demo set."""
    from lerobot_fbwm.scripts import calibrate

    argv = [
        "lerobot-fbwm-calibrate",
        f"--policy.path={checkpoint}",
        f"--dataset.repo_id={demos['repo_id']}",
        f"--dataset.root={demos['root']}",
        "--dataset.video_backend=pyav",
    ]
    with patch.object(sys, "argv", argv):
        return str(calibrate.calibrate())


def checkpoint_dirs(train_dir: Path) -> list[Path]:
    """Saved checkpoints in training order (the last one is the final policy)."""
    dirs = sorted(p for p in (train_dir / "checkpoints").iterdir() if p.is_dir() and not p.is_symlink())
    return [p / "pretrained_model" for p in dirs]


def mean_mse(result: EpisodeBatchResult, kind: str = "rollout") -> dict[str, float]:
    """Mean latent MSE of the open-loop and feedback world model over all valid chunks.

    ``kind="rollout"``: the beliefs accumulated since the episode start (the paper's Base WM vs
    Feedback WM); ``kind="one_step"``: f(z_t, A) and z_fb(A) against z_{t+1}.
    """
    suffix = "_rollout_mse" if kind == "rollout" else "_mse"

    def pooled(name: str) -> np.ndarray:
        episodes = [e for e in result.latent_mse.get(name + suffix, []) if e.size]
        return np.concatenate(episodes) if episodes else np.empty(0)

    open_loop, feedback = pooled("open_loop"), pooled("feedback")
    if not open_loop.size:
        return {"open_loop": float("nan"), "feedback": float("nan"), "reduction": float("nan"), "steps": 0}
    ol, fb = float(open_loop.mean()), float(feedback.mean())
    return {"open_loop": ol, "feedback": fb, "reduction": mse_reduction(ol, fb), "steps": int(open_loop.size)}


class Benchmark:
    def __init__(self, task: str, preset_name: str, preset: BenchPreset, output_dir: Path, command: str):
        if task not in TASKS:
            raise ValueError(f"Unknown task {task!r}; choose one of {sorted(TASKS)}.")
        self.task, self.preset_name, self.preset = task, preset_name, preset
        self.output_dir = Path(output_dir)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        self.command = command
        self.validation_seeds = list(range(VALIDATION_SEED, VALIDATION_SEED + preset.validation_episodes))
        self.test_seeds = list(range(TEST_SEED, TEST_SEED + preset.eval_episodes))
        self.envs = {"id": make_env_config(task, 0.0), "ood": make_env_config(task, OOD_JOINT_NOISE_STD)}
        methods = 4 + (3 if preset.rollout_baselines else 0)
        # collect + train + tune, one eval per method and setting; rollouts + 2 merges + 3 retrainings
        # + 1 calibration.
        self.stages = StageRunner(
            self.output_dir, total=3 + 2 * methods + (7 if preset.rollout_baselines else 0)
        )

    # ---------------------------------------------------------------- stages
    def collect_demos(self) -> dict[str, Any]:
        from lerobot_fbwm.scripts.collect import collect

        root = self.output_dir / "data" / "demos"
        if root.exists():
            shutil.rmtree(root)
        summary = collect(
            self.envs["id"],
            self.preset.num_demos,
            "local/bench_demos",
            root,
            seed=DEMO_SEED,
            use_videos=False,
        )
        return {
            "repo_id": "local/bench_demos",
            "root": str(root),
            "kept": summary.episodes_kept,
            "attempted": summary.episodes_attempted,
            "expert_success_rate": summary.success_rate,
        }

    def record_rollouts(self, checkpoints: list[str]) -> dict[str, Any]:
        """In-distribution rollouts of intermediate base-policy checkpoints (paper appendix)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        cfg = self.envs["id"]
        roots = {name: self.output_dir / "data" / f"rollouts_{name}" for name in ("all", "success")}
        datasets = {}
        for name, root in roots.items():
            if root.exists():
                shutil.rmtree(root)
            datasets[name] = LeRobotDataset.create(
                f"local/bench_rollouts_{name}",
                fps=cfg.fps,
                features=cfg.dataset_features(False),
                root=root,
                use_videos=False,
                robot_type=cfg.type,
            )
        successes: list[bool] = []
        for index, checkpoint in enumerate(checkpoints):
            evaluator = RolloutRecorder(Path(checkpoint), cfg, self.preset.eval_batch_size)
            seeds = list(
                range(ROLLOUT_SEED + index * 1000, ROLLOUT_SEED + index * 1000 + self.preset.rollout_episodes)
            )
            try:
                for episode, success in evaluator.record(seeds):
                    successes.append(success)
                    targets = [datasets["all"]] + ([datasets["success"]] if success else [])
                    for dataset in targets:
                        for frame in episode:
                            dataset.add_frame({**frame, "task": cfg.task_description})
                        dataset.save_episode()
            finally:
                evaluator.close()
        for dataset in datasets.values():
            dataset.finalize()
        return {
            "episodes": len(successes),
            "successes": int(sum(successes)),
            "roots": {k: str(v) for k, v in roots.items()},
        }

    def merge(self, demos: dict, rollouts: dict, which: str) -> dict[str, str]:
        from lerobot.datasets.dataset_tools import merge_datasets
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        sources = [LeRobotDataset(demos["repo_id"], root=demos["root"])]
        rollout_root = rollouts["roots"][which]
        if (which == "all" and rollouts["episodes"]) or (which == "success" and rollouts["successes"]):
            sources.append(LeRobotDataset(f"local/bench_rollouts_{which}", root=rollout_root))
        root = self.output_dir / "data" / f"demos_plus_{which}"
        if root.exists():
            shutil.rmtree(root)
        if len(sources) == 1:  # no rollouts of that kind: the augmented set is the demo set
            shutil.copytree(demos["root"], root)
        else:
            merge_datasets(sources, f"local/bench_demos_plus_{which}", root)
        return {"repo_id": f"local/bench_demos_plus_{which}", "root": str(root)}

    def tune(self, checkpoint: str) -> dict[str, Any]:
        """Tune every guided method on its own (TUNED_FIELDS), on the OOD validation seeds.

        An ablation is thus not handicapped by settings chosen for another method.
        """
        evaluator = PolicyEvaluator(Path(checkpoint), {"ood": self.envs["ood"]}, self.preset.eval_batch_size)
        try:
            return {"methods": {m: self._search(evaluator, m, f) for m, f in TUNED_FIELDS.items()}}
        finally:
            evaluator.close()

    def _search(self, evaluator: PolicyEvaluator, method: str, fields: tuple[str, ...]) -> dict[str, Any]:
        """Coordinate search: the grid of (strength, tau_g), then each other field in turn.

        Strength 0 (the unguided policy) is scored once. Ties go to the weaker setting (the grid runs
        from weak to strong and only a strictly better rate replaces the best). The chosen point is the
        best guided one (strength > 0); ``no_gain`` says it does not beat strength 0 on validation.
        """
        p = self.preset
        strength_field = STRENGTH_FIELD[p.guidance_form]
        fields = tuple(strength_field if f == "strength" else f for f in fields)
        values = {
            strength_field: sorted(p.guidance_strengths),
            "guidance_steps": sorted(p.guidance_steps),
            "feedback_gain": p.feedback_gains,
            "action_aware_beta": p.betas,
        }
        guided_strengths = [v for v in values[strength_field] if v > 0] or [max(values[strength_field])]
        best = {name: options[0] for name, options in values.items()}
        best[strength_field] = guided_strengths[0]
        best_score, grid, scored = -1.0, [], set()
        zero_score = None

        def score(candidate: dict) -> float:
            guidance = {"guidance_form": p.guidance_form, **candidate, **METHOD_GUIDANCE[method]}
            rate = float(np.mean(evaluator.evaluate("ood", self.validation_seeds, guidance).successes))
            grid.append({**{k: candidate[k] for k in fields}, "validation_success": rate})
            return rate

        if 0.0 in values[strength_field]:
            zero_score = score({**best, strength_field: 0.0})
        first = [
            {strength_field: s, "guidance_steps": n}
            for s in guided_strengths
            for n in values["guidance_steps"]
        ]
        stages = [first] + [[{name: v} for v in values[name]] for name in fields[2:]]
        for stage in stages:
            for change in stage:
                candidate = {**best, **change}
                key = tuple(sorted(candidate.items()))
                if key in scored:
                    continue
                scored.add(key)
                rate = score(candidate)
                if rate > best_score:
                    best, best_score = candidate, rate
        chosen = {
            "guidance_form": p.guidance_form,
            **best,
            **{k: v for k, v in METHOD_GUIDANCE[method].items() if k in best},
        }
        return {
            "grid": grid,
            "chosen": chosen,
            "validation_success": best_score,
            "strength_zero_success": zero_score,
            "no_gain": zero_score is not None and best_score <= zero_score,
        }

    def evaluate_method(self, checkpoint: str, method: str, chosen: dict, setting: str) -> dict[str, Any]:
        guidance = {**chosen, **METHOD_GUIDANCE[method]}
        evaluator = PolicyEvaluator(
            Path(checkpoint), {setting: self.envs[setting]}, self.preset.eval_batch_size
        )
        try:
            result = evaluator.evaluate(setting, self.test_seeds, guidance, keep_trajectory=True)
            controllability = evaluator.policy.expert_memory.controllability.tolist()
            feedback_dt = evaluator.policy.config.feedback_dt
        finally:
            evaluator.close()
        return {
            "summary": success_summary(result.successes),
            "latent_mse": mean_mse(result, "rollout"),
            "latent_mse_one_step": mean_mse(result, "one_step"),
            "trajectory": result.trajectory,
            "controllability": controllability,
            "guidance": guidance,
            "feedback_dt": feedback_dt,
        }

    # ---------------------------------------------------------------- the whole run
    def run(self) -> dict[str, Any]:
        p, run = self.preset, self.stages.run
        demos = run("collect_demos", self.collect_demos)
        train_dir = self.output_dir / "train" / "fbwm"
        final = str(
            run(
                "train_fbwm",
                lambda: str(
                    train_policy((demos["repo_id"], Path(demos["root"])), train_dir, p.train_steps, p)
                ),
            )
        )
        checkpoints = {"base": final, "std_guidance": final, "feedback_wm": final, "ours": final}

        if p.rollout_baselines:
            intermediate = [str(c) for c in checkpoint_dirs(train_dir)[:-1]] or [final]
            rollouts = run("record_rollouts", lambda: self.record_rollouts(intermediate))
            mixed = run("merge_mixed", lambda: self.merge(demos, rollouts, "all"))
            filtered = run("merge_filtered", lambda: self.merge(demos, rollouts, "success"))
            # Each baseline starts from the final base checkpoint (policy and world model) and trains
            # `retrain_steps` more on its augmented set, so it never gets less training than Base.
            steps = p.retrain_steps or p.train_steps
            warm_start = [f"--policy.base_policy_path={final}", "--policy.load_base_world_model=true"]
            for name, data, extra in (
                ("mixed_bc", mixed, [*warm_start, "--policy.freeze_base_policy=false"]),
                ("filtered_bc", filtered, [*warm_start, "--policy.freeze_base_policy=false"]),
                # Same policy, rollout-enhanced world model; its memory is built from the demos below.
                ("rollout_guidance", mixed, [*warm_start, "--policy.memory_on_save=false"]),
            ):
                out = self.output_dir / "train" / name
                checkpoints[name] = str(
                    run(
                        f"train_{name}",
                        lambda data=data, out=out, extra=extra: str(
                            train_policy((data["repo_id"], Path(data["root"])), out, steps, p, extra)
                        ),
                    )
                )
            # Guidance pulls towards *expert* latents: rebuild the memory from the demos alone.
            run(
                "calibrate_rollout_guidance",
                lambda: calibrate_on_demos(checkpoints["rollout_guidance"], demos),
            )

        tuning = run("tune_guidance", lambda: self.tune(final))
        evaluations: dict[str, dict[str, Any]] = {}
        for method, checkpoint in checkpoints.items():
            chosen = tuning["methods"][TUNING_SOURCE.get(method, method)]["chosen"]
            for setting in ("id", "ood"):
                evaluations[(method, setting)] = run(
                    f"eval_{method}_{setting}",
                    lambda m=method, c=checkpoint, s=setting, g=chosen: self.evaluate_method(c, m, g, s),
                )
        results = self.assemble(demos, tuning, evaluations)
        return results

    def assemble(self, demos: dict, tuning: dict, evaluations: dict) -> dict[str, Any]:
        methods = {}
        for (method, setting), evaluation in evaluations.items():
            methods.setdefault(method, {"label": METHOD_LABELS[method]})[setting] = evaluation["summary"]
        base_ood = evaluations[("base", "ood")]
        gain = base_ood["guidance"]["feedback_gain"]  # the observer's L along the base rollouts
        trajectory = base_ood["trajectory"] or {}
        residual = {}
        if trajectory.get("open_loop"):
            truth = np.asarray(trajectory["ground_truth"])
            open_loop = np.asarray(trajectory["open_loop"])
            dt = base_ood["feedback_dt"]
            gamma = float(np.linalg.norm(truth[1:] - open_loop, axis=-1).max() / dt)
            residual = {
                "norms": trajectory["residual_norms"],
                "gamma": gamma,
                "gain": gain,
                "bound": residual_bound(gain, gamma),
            }
        mse_tables = {}
        for kind in ("latent_mse", "latent_mse_one_step"):
            table = {setting: evaluations[("base", setting)][kind] for setting in ("id", "ood")}
            if ("rollout_guidance", "ood") in evaluations:
                table["ood_rollout_wm"] = evaluations[("rollout_guidance", "ood")][kind]
            for entry in table.values():
                entry["episodes"] = len(self.test_seeds)
            mse_tables[kind] = table
        return {
            "task": self.task,
            "preset": self.preset_name,
            "command": self.command,
            "versions": package_versions(),
            "config": {
                "preset": self.preset.__dict__,
                "env": {
                    k: {"task": str(v.task), "joint_noise_std": v.joint_noise_std, "obs_type": v.obs_type}
                    for k, v in self.envs.items()
                },
                "demos": demos,
            },
            "seeds": {"validation": self.validation_seeds, "test": self.test_seeds},
            "tuning": tuning,
            "methods": methods,
            **mse_tables,
            "controllability": {"weights": base_ood["controllability"]},
            "trajectory": {
                k: trajectory[k] for k in ("ground_truth", *TRAJECTORY_PREDICTIONS) if k in trajectory
            },
            "residual": residual,
            "stage_seconds": self.stages.durations,
        }


class RolloutRecorder(PolicyEvaluator):
    """Base-policy rollouts (guidance off) returned as dataset frames, for the rollout-data baselines."""

    def __init__(self, checkpoint: Path, env_cfg: Any, batch_size: int):
        super().__init__(checkpoint, {"id": env_cfg}, batch_size)
        self.env_cfg = env_cfg

    def record(self, seeds: list[int]):
        self.policy.configure_guidance(guidance="off")
        features = self.env_cfg.dataset_features(False)
        for batch, data, last in self.rollout_batches("id", seeds, return_observations=True):
            for b in range(len(batch)):
                frames = []
                for t in range(last[b] + 1):
                    frame = {"action": data["action"][b, t].numpy().astype(np.float32)}
                    for key, spec in features.items():
                        if key == "action":
                            continue
                        value = data["observation"][key][b, t]
                        if spec["dtype"] in ("image", "video"):
                            value = (value.permute(1, 2, 0).clamp(0, 1) * 255).round().to(dtype=torch.uint8)
                        frame[key] = value.numpy()
                    frames.append(frame)
                yield frames, bool(data["success"][b, : last[b] + 1].any())
