"""The benchmark pipeline: demos -> train -> (rollout baselines) -> tune -> evaluate -> report.

Every stage writes ``stages/<name>.json`` in the output directory when it finishes; a re-run skips
finished stages, so an interrupted benchmark resumes where it stopped.
"""

from __future__ import annotations

import json
import platform
import shutil
import time
from collections import Counter
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lerobot_fbwm.bench.methods import (
    BASE_CHECKPOINT,
    BASE_METHOD,
    METHOD_LABELS,
    METHODS,
    ROLLOUT_WM_METHOD,
    STRENGTH,
    Method,
    guidance_for,
    methods_to_run,
    rollout_baselines,
    tuned_methods,
)
from lerobot_fbwm.bench.oracle import (
    MC_ROWS,
    ORACLE_ROWS,
    STATE_COPY_TOLERANCE,
    evaluate_mc_rows,
    evaluate_oracle_rows,
    oracle_guidance,
    oracle_row_label,
    verify_lookahead,
    verify_state_copy,
)
from lerobot_fbwm.bench.presets import (
    CALIBRATION_SEED,
    DEMO_SEED,
    ONLINE_SEED,
    ROLLOUT_SEED,
    TEST_SEED,
    VALIDATION_SEED,
    WORLD_MODEL_DATA_SEED,
    BenchPreset,
    task_observations,
    task_spec,
)
from lerobot_fbwm.bench.schema import (
    SCHEMA_VERSION,
    BenchResults,
    check_results,
    check_stage,
    write_json_atomically,
)
from lerobot_fbwm.bench.stats import (
    mcnemar_exact,
    mse_reduction,
    residual_bound,
    success_summary,
    white_residual_reduction,
)
from lerobot_fbwm.bench.training_runs import calibrate_on_demos, train_policy
from lerobot_fbwm.bench.tuning import coordinate_search, search_size
from lerobot_fbwm.bench.value_rows import ValueStages, value_baseline_stage_names, value_stage_names
from lerobot_fbwm.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.envs.phases import phase_classifier
from lerobot_fbwm.rollouts import (
    TRAJECTORY_PREDICTIONS,
    EpisodeBatchResult,
    PolicyEvaluator,
    RolloutRecorder,
)
from lerobot_fbwm.training import training_seed
from lerobot_fbwm.value import SUCCESS_FEATURE

# The decomposition rows each world-model variant (``<row>@<variant>``) runs with its own checkpoint.
VARIANT_ROWS = ("rank_wm", "rank_wm_wide")
# Its guided rollouts in an online round: this share ID, the rest OOD.
ONLINE_UNPERTURBED_SHARE = 0.5

# Augmented data set of the rollout-data baselines (``Retraining.data``) -> the stage that builds it.
MERGE_STAGES = {"all": "merge_mixed", "success": "merge_filtered"}
# How the guided methods' diagnostics are measured (stated in results.json and in the report).
PROBE_DESCRIPTION = (
    "first executed chunk of every test episode (its first observation, e_0 = 0), sampled twice "
    "from the same noise: with the method's guidance and at strength 0 (the unguided sampler); "
    "|dA| is the mean |guided - unguided| over the executed chunk, in normalised action units and in "
    "physical ones (the policy's postprocessor), the energies are E_ctrl of that chunk with the "
    "method's own prediction and weights. Sampler diagnostics are running means over every chunk of "
    "the method's test rollouts."
)


def make_env_config(
    task: str, joint_noise_std: float, image_size: int | None = None, scene: str | None = None
):
    """The env config of a bench task; ``image_size`` replaces an image task's camera size, ``scene`` the
    task's default scene."""
    from lerobot.envs.configs import EnvConfig

    spec = task_spec(task)
    env_cls = EnvConfig.get_choice_class(spec.pop("type"))
    if image_size is not None and task_observations(task) == "images":
        spec["image_size"] = image_size
    if scene is not None:
        spec["scene"] = scene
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
    """Runs the declared stages (``plan``: their names in order, a name once per run) once each; results
    are cached as JSON so re-runs resume, and a cached stage in another schema is refused
    (``schema.check_stage``)."""

    def __init__(self, output_dir: Path, plan: list[str]):
        self.dir = output_dir / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log_path = output_dir / "stage_log.txt"
        self.plan = plan
        self.count = 0
        self.durations: dict[str, float] = {}

    @property
    def total(self) -> int:
        return len(self.plan)

    def run(self, name: str, fn: Callable[[], Any], scratch: Path | None = None) -> Any:
        """Stage ``name``'s result: the cached record's, or ``fn()``'s, cached. ``scratch`` is a folder
        the stage keeps partial work in while it runs (a Monte-Carlo stage's finished rows); it goes once
        the record is written, so that deleting the record recomputes the stage, as ``check_stage`` says."""
        # The progress total is the plan's length: a stage run out of the plan would make it wrong.
        if self.count >= len(self.plan) or self.plan[self.count] != name:
            expected = self.plan[self.count] if self.count < len(self.plan) else "the end of the plan"
            raise RuntimeError(f"Stage {name!r} runs where the bench's stage plan has {expected!r}.")
        self.count += 1
        path = self.dir / f"{name}.json"
        prefix = f"[stage {self.count}/{self.total}] {name}"
        if path.exists():
            record = json.loads(path.read_text())
            check_stage(name, record, path)
            self._log(f"{prefix}: done earlier, skipped")
        else:
            self._log(f"{prefix}: running")
            start = time.perf_counter()
            result = fn()
            record = {
                "result": result,
                "seconds": time.perf_counter() - start,
                "schema_version": SCHEMA_VERSION,
            }
            write_json_atomically(path, record)
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)
            self._log(f"{prefix}: finished in {record['seconds']:.1f} s")
        self.durations[name] = record["seconds"]
        return record["result"]

    def _log(self, line: str) -> None:
        stamped = f"{time.strftime('%H:%M:%S')} {line}"
        print(stamped, flush=True)
        with self.log_path.open("a") as handle:
            handle.write(stamped + "\n")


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
        return {
            "open_loop": float("nan"),
            "feedback": float("nan"),
            "reduction": float("nan"),
            "steps": 0,
            "chunks_per_episode": [],
        }
    ol, fb = float(open_loop.mean()), float(feedback.mean())
    return {
        "open_loop": ol,
        "feedback": fb,
        "reduction": mse_reduction(ol, fb),
        "steps": int(open_loop.size),
        # Valid chunks per episode: what the white-residual reference averages over.
        "chunks_per_episode": [int(e.size) for e in result.latent_mse.get("open_loop" + suffix, [])],
    }


def calibrated_one_step(result: EpisodeBatchResult, memory: Any) -> dict[str, Any] | None:
    """One-step latent MSE, open loop and corrected with the memory's calibrated gain, along the
    episodes' residual chains (the observer's recursion, ``feedback_gain.one_step_errors``).

    None without a calibrated gain or without a residual.
    """
    from lerobot_fbwm.feedback_gain import one_step_errors

    chains = [c for c in result.residual_chains if len(c)]
    if memory.feedback_gain_dt.numel() == 0 or not chains:
        return None
    gain_dt = memory.feedback_gain_dt.detach().double().cpu()
    open_loop, corrected = one_step_errors(chains, gain_dt)
    steps = sum(len(c) for c in chains)
    ol, fb = (float(error.sum()) / (steps * gain_dt.numel()) for error in (open_loop, corrected))
    return {
        "open_loop": ol,
        "feedback": fb,
        "reduction": mse_reduction(ol, fb),
        "steps": steps,
        "dims_fed_back": int((gain_dt > 0).sum()),
        "dims": int(gain_dt.numel()),
        "gain_source": memory.metadata.get("gain_source"),
    }


class Benchmark:
    def __init__(
        self,
        task: str,
        preset_name: str,
        preset: BenchPreset,
        output_dir: Path,
        command: str,
        progress: bool = True,
    ):
        spec = task_spec(task)  # validates
        if task_observations(task) == "images" and preset.image_policy_flags:
            preset = preset.with_overrides(policy_flags=[*preset.policy_flags, *preset.image_policy_flags])
        self.task, self.preset_name, self.preset = task, preset_name, preset
        self.output_dir = Path(output_dir)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        self.command = command
        self.progress = progress
        self.validation_seeds = list(range(VALIDATION_SEED, VALIDATION_SEED + preset.validation_episodes))
        self.test_seeds = list(range(TEST_SEED, TEST_SEED + preset.eval_episodes))
        self.oracle_seeds = self.test_seeds[: preset.oracle_episodes or preset.eval_episodes]
        self.mc_seeds = self.test_seeds[: preset.mc_episodes or len(self.oracle_seeds)]
        unknown = sorted(set(preset.mc_rows) - set(MC_ROWS))
        if preset.mc_oracle and (unknown or not preset.mc_rows):
            raise ValueError(
                f"--mc_rows={list(preset.mc_rows)} needs one or more of {sorted(MC_ROWS)}"
                + (f" ({', '.join(unknown)} is not one)" if unknown else "")
                + "; --mc_oracle=false leaves the Monte-Carlo rows out."
            )
        # Every env the bench makes (collection, calibration, tuning, evaluation, oracle and Monte-Carlo
        # rows) is one of these two, so the scene and the OOD sigma reach them all.
        self.envs = {
            setting: make_env_config(task, noise, preset.image_size, preset.scene)
            for setting, noise in (("id", 0.0), ("ood", preset.ood_joint_noise_std))
        }
        self.phase_classifier = phase_classifier(spec["type"], spec["task"])
        self.methods = methods_to_run(preset.rollout_baselines)
        self.stages = StageRunner(self.output_dir, self.stage_plan())

    def stage_plan(self) -> list[str]:
        """Every stage ``run`` runs, in order, for this preset: the progress total and the check that
        ``run`` keeps to it (``StageRunner``)."""
        p = self.preset
        plan = ["collect_demos"]
        plan += ["collect_wm_data", "merge_wm_data"] if p.wm_data_episodes else []
        plan += ["train_fbwm", "calibrate_own_rollouts"]
        if p.rollout_baselines:
            baselines = rollout_baselines()
            plan.append("record_rollouts")
            plan += [
                stage
                for which, stage in MERGE_STAGES.items()
                if any(m.retraining.data == which for m in baselines)
            ]
            plan += [f"train_{m.name}" for m in baselines]
            plan += [f"calibrate_{m.name}" for m in baselines if m.retraining.calibrate_on_demos]
        plan.append("tune_guidance")
        plan += [f"eval_{m.name}_{s}" for m in self.methods for s in ("id", "ood")]
        plan += ["oracle_id", "oracle_ood"]
        variants = []
        if p.online_rounds:
            plan.append("online_wm")
            variants.append("online")
        if p.ensemble_members > 1:
            plan += ["train_wm_ensemble", "calibrate_wm_ensemble"]
            variants.append("ensemble")
        variants += p.oracle_retrievals
        plan += [f"oracle_{v}_{s}" for v in variants for s in ("id", "ood")]
        plan += ["retrieval_goal_error"] if p.oracle_retrievals else []
        plan += value_stage_names() if p.value_episodes else []
        plan += ["oracle_mc_id", "oracle_mc_ood"] if p.mc_oracle else []
        plan += value_baseline_stage_names() if p.value_episodes and p.value_baselines else []
        return plan

    # ---------------------------------------------------------------- stages
    def _collect(self, name: str, episodes: int, seed: int, **options: Any) -> tuple[str, Path, Any]:
        """One scripted-expert collection in the ID env into ``data/<name>`` (replaced if it exists)."""
        from lerobot_fbwm.collection import collect

        root = self.output_dir / "data" / name
        if root.exists():
            shutil.rmtree(root)
        repo_id = f"local/bench_{name}"
        summary = collect(
            self.envs["id"],
            episodes,
            repo_id,
            root,
            seed=seed,
            use_videos=False,
            progress=self.progress,
            **options,
        )
        return repo_id, root, summary

    def collect_demos(self) -> dict[str, Any]:
        repo_id, root, summary = self._collect(
            "demos", self.preset.num_demos, DEMO_SEED, demo_style=self.preset.demo_style
        )
        return {
            "repo_id": repo_id,
            "root": str(root),
            "kept": summary.episodes_kept,
            "attempted": summary.episodes_attempted,
            "expert_success_rate": summary.success_rate,
            "demo_style": self.preset.demo_style,
            "variety": summary.variety(),
        }

    def regime(self, demos: dict[str, Any]) -> dict[str, Any]:
        """What the policy observes, from how many demos of which style (the paper: images, 20 % of
        the proficient-human demos)."""
        return {
            "observations": task_observations(self.task),
            "num_demos": demos["kept"],
            "demo_style": demos["demo_style"],
            "scene": self.envs["id"].scene,
            "ood_joint_noise_std": self.preset.ood_joint_noise_std,
        }

    def collect_world_model_data(self, demos: dict[str, Any]) -> dict[str, Any]:
        """Perturbed-execution episodes for the world model: the expert's actions plus N(0, sigma^2)
        noise, sigma = ``wm_data_noise`` times the demos' half action range per dimension (the policy's
        MIN_MAX units), failures kept."""
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        stats = LeRobotDatasetMetadata(demos["repo_id"], root=demos["root"]).stats["action"]
        half_range = (np.asarray(stats["max"], np.float64) - np.asarray(stats["min"], np.float64)) / 2
        std = (self.preset.wm_data_noise * half_range).tolist()
        repo_id, root, summary = self._collect(
            "world_model",
            self.preset.wm_data_episodes,
            WORLD_MODEL_DATA_SEED,
            keep_failed=True,
            action_noise_std=std,
        )
        return {
            "repo_id": repo_id,
            "root": str(root),
            "episodes": summary.episodes_kept,
            "success_rate": summary.success_rate,
            "action_noise_std": std,
        }

    def merge_world_model_data(self, demos: dict[str, Any], world_model: dict[str, Any]) -> dict[str, Any]:
        """Demos first, then the world-model-only episodes (their indices start at the demo count)."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        sources = [LeRobotDataset(d["repo_id"], root=d["root"]) for d in (demos, world_model)]
        merged = self._merged("demos_plus_world_model", sources)
        return {**merged, "world_model_only_from_episode": demos["kept"]}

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
                features={**cfg.dataset_features(False), **SUCCESS_FEATURE},
                root=root,
                use_videos=False,
                robot_type=cfg.type,
            )
        successes: list[bool] = []
        episodes = self.preset.rollout_episodes
        with tqdm(
            total=len(checkpoints) * episodes, desc="recording rollouts", disable=not self.progress
        ) as bar:
            for index, checkpoint in enumerate(checkpoints):
                recorder = RolloutRecorder(Path(checkpoint), cfg, self.preset.eval_batch_size)
                seeds = list(range(ROLLOUT_SEED + index * 1000, ROLLOUT_SEED + index * 1000 + episodes))
                try:
                    for episode, success in recorder.record(seeds):
                        successes.append(success)
                        targets = [datasets["all"]] + ([datasets["success"]] if success else [])
                        for dataset in targets:
                            for frame in episode:
                                dataset.add_frame({**frame, "task": cfg.task_description})
                            dataset.save_episode()
                        bar.update(1)
                        bar.set_postfix(checkpoint=index + 1, successes=sum(successes))
                finally:
                    recorder.close()
        for dataset in datasets.values():
            dataset.finalize()
        return {
            "episodes": len(successes),
            "successes": int(sum(successes)),
            "roots": {k: str(v) for k, v in roots.items()},
        }

    def merge(self, demos: dict, rollouts: dict, which: str) -> dict[str, str]:
        """Demos plus the rollouts of that kind; the demo set alone where there are none."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        sources = [LeRobotDataset(demos["repo_id"], root=demos["root"])]
        rollout_root = rollouts["roots"][which]
        if (which == "all" and rollouts["episodes"]) or (which == "success" and rollouts["successes"]):
            sources.append(LeRobotDataset(f"local/bench_rollouts_{which}", root=rollout_root))
        return self._merged(f"demos_plus_{which}", sources)

    def _merged(self, name: str, sources: list[Any]) -> dict[str, str]:
        """``sources`` (LeRobotDatasets) merged in order into ``data/<name>`` (replaced if it exists); a
        single source is copied as it is."""
        from lerobot.datasets.dataset_tools import merge_datasets

        root = self.output_dir / "data" / name
        if root.exists():
            shutil.rmtree(root)
        repo_id = f"local/bench_{name}"
        if len(sources) == 1:
            shutil.copytree(sources[0].root, root)
        else:
            merge_datasets(sources, repo_id, root)
        return {"repo_id": repo_id, "root": str(root)}

    def calibrate_own_rollouts(self, checkpoint: str) -> dict[str, Any]:
        """``lerobot-fbwm-calibrate --rollout_env``'s pass on the base checkpoint: unguided ID rollouts on
        their own seeds refit the OOD gate and the calibrated feedback gain (the demo gain is ~0: on its
        training demos the world model's residual is white)."""
        from lerobot_fbwm.rollouts import calibrate_checkpoint_on_rollouts

        seeds = list(range(CALIBRATION_SEED, CALIBRATION_SEED + self.preset.calibration_episodes))
        summary = calibrate_checkpoint_on_rollouts(
            Path(checkpoint), self.envs["id"], seeds, self.preset.eval_batch_size
        )
        return {k: v for k, v in summary.items() if k != "path"}

    def search_values(self) -> dict[str, list]:
        """The options of every guidance field the tuning sets (untuned fields take the first one)."""
        p = self.preset
        return {
            STRENGTH_FIELD[p.guidance_form]: list(p.guidance_strengths),
            "guidance_steps": list(p.guidance_steps),
            "feedback_gain": list(p.feedback_gains),
            "action_aware_beta": list(p.betas),
        }

    def tuned_fields(self, method: Method) -> tuple[str, ...]:
        strength_field = STRENGTH_FIELD[self.preset.guidance_form]
        return tuple(strength_field if f == STRENGTH else f for f in method.tuned_fields)

    def tune(self, checkpoint: str) -> dict[str, Any]:
        """Tune every guided method on its own (``Method.tuned_fields``), on the OOD validation seeds.

        An ablation is thus not handicapped by settings chosen for another method.
        """
        strength_field = STRENGTH_FIELD[self.preset.guidance_form]
        values = self.search_values()
        total = sum(search_size(values, self.tuned_fields(m), strength_field) for m in tuned_methods())
        evaluator = PolicyEvaluator(Path(checkpoint), {"ood": self.envs["ood"]}, self.preset.eval_batch_size)
        try:
            with tqdm(total=total, desc="tuning guidance", disable=not self.progress) as bar:
                return {"methods": {m.name: self.tune_method(evaluator, m, bar) for m in tuned_methods()}}
        finally:
            evaluator.close()

    def tune_method(self, evaluator: Any, method: Method, bar: tqdm | None = None) -> dict[str, Any]:
        """The coordinate search (``tuning.coordinate_search``) of one method's tuned fields.

        ``evaluator.evaluate(setting, seeds, guidance)`` scores a candidate by its validation success.
        """
        p = self.preset
        strength_field = STRENGTH_FIELD[p.guidance_form]

        def score(candidate: dict[str, Any]) -> float:
            guidance = guidance_for(method, {"guidance_form": p.guidance_form, **candidate})
            rate = float(np.mean(evaluator.evaluate("ood", self.validation_seeds, guidance).successes))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(method=method.name, success=f"{rate:.2f}")
            return rate

        found = coordinate_search(self.search_values(), self.tuned_fields(method), score, strength_field)
        best = found["best"]
        chosen = {
            "guidance_form": p.guidance_form,
            **best,
            **{k: v for k, v in method.guidance.items() if k in best},
        }
        return {
            "grid": found["grid"],
            "chosen": chosen,
            "validation_success": found["validation_success"],
            "strength_zero_success": found["strength_zero_success"],
            "no_gain": found["no_gain"],
            "validation_episodes": len(self.validation_seeds),
        }

    def evaluate_method(self, checkpoint: str, method: Method, chosen: dict, setting: str) -> dict[str, Any]:
        guidance = guidance_for(method, chosen)
        evaluator = PolicyEvaluator(
            Path(checkpoint), {setting: self.envs[setting]}, self.preset.eval_batch_size
        )
        try:
            result = evaluator.evaluate(
                setting,
                self.test_seeds,
                guidance,
                keep_trajectory=True,
                phase_classifier=self.phase_classifier,
            )
            diagnostics = None
            if method.guided:
                diagnostics = {
                    "first_chunk": evaluator.first_chunk_probe(setting, self.test_seeds, guidance),
                    "sampler": result.sampler,
                    "gate_quantile": evaluator.policy.config.guidance_gate_quantile,
                    "residual_autocorrelation": evaluator.residual_autocorrelation(),
                }
            memory = evaluator.policy.expert_memory
            controllability = memory.controllability.tolist()
            feedback_dt = evaluator.policy.config.feedback_dt
        finally:
            evaluator.close()
        return {
            "summary": success_summary(result.successes),
            "latent_mse": mean_mse(result, "rollout"),
            "latent_mse_one_step": mean_mse(result, "one_step"),
            # Unguided: the gain does not change the actions, so the calibrated gain's one-step error
            # follows exactly from the residuals of these very rollouts.
            "latent_mse_one_step_calibrated": None if method.guided else calibrated_one_step(result, memory),
            "trajectory": result.trajectory,
            "controllability": controllability,
            "guidance": guidance,
            "feedback_dt": feedback_dt,
            "diagnostics": diagnostics,
            # Episodes per task phase reached (envs/phases.py); None for a task without object states.
            "phases": dict(Counter(result.phases)) if result.phases else None,
            # Mean nearest-expert distance of the latents observed inside the episodes (any method).
            "visited_distance": float(np.mean(result.visited_distances))
            if result.visited_distances
            else None,
        }

    def evaluate_oracle(
        self, checkpoint: str, settings: dict, setting: str, rows: tuple[str, ...] = tuple(ORACLE_ROWS)
    ) -> dict[str, Any]:
        """The decomposition ``rows`` (bench/oracle.py) on the oracle seeds of ``setting``, after the state
        copy's self-check on this task (the rows are meaningless unless the copy is exact)."""
        env_config = self.envs[setting]
        deviation = verify_state_copy(env_config.make_env, seed=self.oracle_seeds[0])
        if deviation >= STATE_COPY_TOLERANCE:
            raise RuntimeError(
                f"The simulator-state copy of {self.task} is not exact (max |obs difference| {deviation:.3g}): "
                "the oracle rows would not measure the true energy."
            )
        p = self.preset
        evaluator = PolicyEvaluator(Path(checkpoint), {setting: env_config}, p.eval_batch_size)
        try:
            found = evaluate_oracle_rows(
                evaluator,
                setting,
                self.oracle_seeds,
                settings,
                p.oracle_candidates,
                p.oracle_candidate_noise,
                [ORACLE_ROWS[name] for name in rows],
            )
        finally:
            evaluator.close()
        return {"rows": found, "state_copy_max_deviation": deviation}

    # ---------------------------------------------------------------- world-model variants
    def world_model_variants(
        self, final: str, training_data: dict[str, Any], settings: dict
    ) -> tuple[dict[str, tuple[str, dict]], dict[str, Any]]:
        """The variants' checkpoints and the guidance fields their rows add, and what their stages
        measured (``wm_variants`` in results.json)."""
        p, run = self.preset, self.stages.run
        variants: dict[str, tuple[str, dict]] = {}
        summaries: dict[str, Any] = {}
        if p.online_rounds:
            guidance = oracle_guidance(
                ORACLE_ROWS["rank_wm_wide"], settings, p.oracle_candidates, p.oracle_candidate_noise
            )
            online = run("online_wm", lambda: self.online_world_model(final, training_data, guidance))
            variants["online"] = (online["checkpoint"], {})
            summaries["online"] = online
        if p.ensemble_members > 1:
            ensemble = run("train_wm_ensemble", lambda: self.train_ensemble(final, training_data))
            calibration = run("calibrate_wm_ensemble", lambda: self.calibrate_own_rollouts(ensemble))
            fields = {"disagreement_penalty": p.ensemble_penalty, "disagreement_gate": p.ensemble_gate}
            variants["ensemble"] = (ensemble, fields)
            summaries["ensemble"] = {
                "checkpoint": ensemble,
                "members": p.ensemble_members,
                "steps": p.ensemble_steps or p.train_steps,
                **fields,
                "calibration": calibration,
            }
        return variants, summaries

    def online_world_model(self, checkpoint: str, training_data: dict[str, Any], guidance: dict) -> dict:
        """``lerobot-fbwm-online-wm``'s rounds: rank_wm_wide's guided rollouts on their own seeds (half ID,
        half OOD), each followed by a frozen-policy fine-tune of the world model and the refit of the
        gate and gain on unguided ID rollouts."""
        from lerobot_fbwm.online_world_model import run_online_rounds

        p = self.preset
        return run_online_rounds(
            Path(checkpoint),
            (training_data["repo_id"], Path(training_data["root"])),
            self.envs["ood"],
            guidance,
            self.output_dir / "online_wm",
            rounds=p.online_rounds,
            episodes=p.online_episodes,
            steps=p.online_steps,
            batch_size=p.batch_size,
            first_seed=ONLINE_SEED,
            unperturbed_share=ONLINE_UNPERTURBED_SHARE,
            rollout_batch_size=p.eval_batch_size,
            calibration_episodes=p.calibration_episodes,
            progress=self.progress,
        )

    def train_ensemble(self, checkpoint: str, training_data: dict[str, Any]) -> str:
        """A ``ensemble_members``-member world model trained from scratch with the base policy frozen, on
        the base policy's own training data."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        from lerobot_fbwm.training import demo_episode_count, train_world_model

        p = self.preset
        episodes = LeRobotDatasetMetadata(training_data["repo_id"], root=training_data["root"]).total_episodes
        demo_episodes = demo_episode_count(PreTrainedConfig.from_pretrained(checkpoint), episodes)
        tuned = train_world_model(
            Path(checkpoint),
            (training_data["repo_id"], Path(training_data["root"])),
            self.output_dir / "train" / "wm_ensemble",
            p.ensemble_steps or p.train_steps,
            p.batch_size,
            demo_episodes,
            load_world_model=False,
            overrides={"wm_ensemble_size": p.ensemble_members},
        )
        return str(tuned)

    # ---------------------------------------------------------------- the whole run
    def run(self) -> dict[str, Any]:
        """Every stage, each ``lerobot-train`` run with the preset's ``train_seed`` (``training_seed``)."""
        with training_seed(self.preset.train_seed):
            return self._run()

    def _run(self) -> dict[str, Any]:
        p, run = self.preset, self.stages.run
        demos = run("collect_demos", self.collect_demos)
        training_data, training_flags = demos, []
        if p.wm_data_episodes:
            world_model = run("collect_wm_data", lambda: self.collect_world_model_data(demos))
            training_data = run("merge_wm_data", lambda: self.merge_world_model_data(demos, world_model))
            training_flags = [
                f"--policy.world_model_only_from_episode={training_data['world_model_only_from_episode']}"
            ]
        train_dir = self.output_dir / "train" / "fbwm"
        final = str(
            run(
                "train_fbwm",
                lambda: str(
                    train_policy(
                        (training_data["repo_id"], Path(training_data["root"])),
                        train_dir,
                        p.train_steps,
                        p,
                        training_flags,
                    )
                ),
            )
        )
        checkpoints = {BASE_CHECKPOINT: final}
        # The OOD gate and the calibrated feedback gain from the base policy's own unguided rollouts.
        calibration = run("calibrate_own_rollouts", lambda: self.calibrate_own_rollouts(final))

        if p.rollout_baselines:
            # The first ``rollout_checkpoints`` saves before the final one (bench/training_runs.py).
            saved = checkpoint_dirs(train_dir)[:-1][: p.rollout_checkpoints]
            intermediate = [str(c) for c in saved] or [final]
            rollouts = run("record_rollouts", lambda: self.record_rollouts(intermediate))
            augmented = {
                which: run(stage, lambda which=which: self.merge(demos, rollouts, which))
                for which, stage in MERGE_STAGES.items()
                if any(m.retraining.data == which for m in rollout_baselines())
            }
            # Each baseline starts from the final base checkpoint (policy and world model) and trains
            # `retrain_steps` more on its augmented set, so it never gets less training than Base.
            steps = p.retrain_steps or p.train_steps
            warm_start = [f"--policy.base_policy_path={final}", "--policy.load_base_world_model=true"]
            for method in rollout_baselines():
                data, out = augmented[method.retraining.data], self.output_dir / "train" / method.name
                extra = [*warm_start, *method.retraining.flags]
                checkpoints[method.name] = str(
                    run(
                        f"train_{method.name}",
                        lambda data=data, out=out, extra=extra: str(
                            train_policy((data["repo_id"], Path(data["root"])), out, steps, p, extra)
                        ),
                    )
                )
            # Guidance pulls towards *expert* latents: rebuild those memories from the demos alone.
            for method in rollout_baselines():
                if method.retraining.calibrate_on_demos:
                    run(
                        f"calibrate_{method.name}",
                        lambda c=checkpoints[method.name]: calibrate_on_demos(c, demos),
                    )

        tuning = run("tune_guidance", lambda: self.tune(final))
        evaluations: dict[tuple[str, str], dict[str, Any]] = {}
        for method in self.methods:
            checkpoint = checkpoints[method.checkpoint]
            chosen = tuning["methods"][method.settings_from]["chosen"]
            for setting in ("id", "ood"):
                evaluations[(method.name, setting)] = run(
                    f"eval_{method.name}_{setting}",
                    lambda m=method, c=checkpoint, s=setting, g=chosen: self.evaluate_method(c, m, g, s),
                )
        # Ranked with the settings tuned for Ours (its beta and gain shape the learned energy).
        oracle_settings = tuning["methods"]["ours"]["chosen"]
        oracle = {
            setting: run(
                f"oracle_{setting}", lambda s=setting: self.evaluate_oracle(final, oracle_settings, s)
            )
            for setting in ("id", "ood")
        }
        variants, variant_summaries = self.world_model_variants(final, training_data, oracle_settings)
        # A world-model variant adds its learned rows; another expert retrieval every decomposition row.
        variant_rows = {v: (c, f, VARIANT_ROWS) for v, (c, f) in variants.items()}
        variant_rows |= {r: (final, {"expert_retrieval": r}, tuple(ORACLE_ROWS)) for r in p.oracle_retrievals}
        for variant, (checkpoint, fields, rows) in variant_rows.items():
            for setting in ("id", "ood"):
                found = run(
                    f"oracle_{variant}_{setting}",
                    lambda c=checkpoint, f=fields, s=setting, r=rows: self.evaluate_oracle(
                        c, {**oracle_settings, **f}, s, r
                    ),
                )
                oracle[setting]["rows"].update(
                    {f"{name}@{variant}": row for name, row in found["rows"].items()}
                )
        goal_errors = None
        if p.oracle_retrievals:
            goal_errors = run("retrieval_goal_error", lambda: self.retrieval_goal_error(final, demos))
        value, value_checkpoints = None, {}
        value_stages = ValueStages(self)
        if p.value_episodes:
            value, value_checkpoints = value_stages.run(final, demos, tuning, evaluations)
        mc_setup = None
        if p.mc_oracle:
            # On the value checkpoint where there is one: the same policy, and V's ranking of the very
            # candidates the lookahead scores.
            mc_checkpoint = value_checkpoints.get("mixed", final)
            for setting in ("id", "ood"):
                found = run(
                    f"oracle_mc_{setting}",
                    lambda s=setting: self.evaluate_mc_oracle(mc_checkpoint, oracle_settings, s),
                    scratch=self.mc_row_dir(setting),
                )
                oracle[setting]["rows"].update(found["rows"])
                oracle[setting].setdefault("mc_self_check", found["self_check"])
            mc_setup = {
                "checkpoint": mc_checkpoint,
                "episodes": len(self.mc_seeds),
                "draws": p.mc_draws,
                "horizon_chunks": p.mc_horizon_chunks,
                "self_check": {s: oracle[s]["mc_self_check"] for s in ("id", "ood")},
            }
        # After the Monte-Carlo rows: the longest stages come last.
        if value is not None and p.value_baselines:
            value_stages.run_baselines(final, demos, tuning, evaluations, value)
        return self.assemble(
            demos,
            tuning,
            evaluations,
            calibration,
            oracle,
            wm_variants=variant_summaries or None,
            value=value,
            mc_setup=mc_setup,
            retrieval=goal_errors,
        )

    def retrieval_goal_error(self, checkpoint: str, demos: dict[str, Any]) -> dict[str, Any] | None:
        """The retrieved expert frame's goal error along Base's OOD rollouts on the oracle seeds, with the
        policy's own retrieval and every ``oracle_retrievals`` one (bench/retrieval.py)."""
        from lerobot.configs.policies import PreTrainedConfig

        from lerobot_fbwm.bench.retrieval import retrieval_goal_errors

        own = PreTrainedConfig.from_pretrained(checkpoint).expert_retrieval
        retrievals = list(dict.fromkeys([own, *self.preset.oracle_retrievals]))
        return retrieval_goal_errors(
            Path(checkpoint),
            self.envs["ood"],
            demos,
            self.oracle_seeds,
            self.preset.eval_batch_size,
            retrievals,
        )

    def evaluate_mc_oracle(self, checkpoint: str, settings: dict, setting: str) -> dict[str, Any]:
        """The Monte-Carlo rows on the MC seeds of ``setting``, after the lookahead's self-check (in the
        live batch shape it must reproduce the live episodes exactly)."""
        p = self.preset
        evaluator = PolicyEvaluator(Path(checkpoint), {setting: self.envs[setting]}, p.eval_batch_size)
        try:
            check = verify_lookahead(evaluator, setting, self.mc_seeds[: p.eval_batch_size])
            if not check["exact"]:
                raise RuntimeError(
                    f"The Monte-Carlo lookahead does not reproduce the live rollout on {self.task} ({check}): "
                    "its rows would not measure the outcome of the candidates."
                )
            rows = evaluate_mc_rows(
                evaluator,
                setting,
                self.mc_seeds,
                settings,
                p.oracle_candidates,
                p.oracle_candidate_noise,
                draws=p.mc_draws,
                horizon_chunks=p.mc_horizon_chunks,
                rows=[MC_ROWS[name] for name in p.mc_rows],
                row_dir=self.mc_row_dir(setting),
            )
        finally:
            evaluator.close()
        return {"rows": rows, "self_check": check}

    def mc_row_dir(self, setting: str) -> Path:
        """Where the rows of stage ``oracle_mc_<setting>`` are kept as they finish, until its record is
        written."""
        return self.stages.dir / f"oracle_mc_{setting}.rows"

    def diagnostics(self, evaluations: dict) -> dict[str, Any]:
        """Per guided method: the ID and OOD diagnostics and the memory's residual autocorrelation."""
        methods: dict[str, dict[str, Any]] = {}
        for (method, setting), evaluation in evaluations.items():
            found = evaluation["diagnostics"]
            if found is None:  # unguided
                continue
            entry = methods.setdefault(method, {"label": METHOD_LABELS[method]})
            entry[setting] = {k: v for k, v in found.items() if k != "residual_autocorrelation"}
            entry["residual_autocorrelation"] = found["residual_autocorrelation"]
        return {"probe": PROBE_DESCRIPTION, "test_episodes": len(self.test_seeds), "methods": methods}

    def oracle_results(self, oracle: dict[str, dict], evaluations: dict) -> dict[str, Any]:
        """``oracle.<row>.<id|ood>`` success with McNemar against Base on the same episodes, and
        ``oracle.<row>.diagnostics`` (OOD; ``diagnostics_id`` in distribution)."""
        rows: dict[str, Any] = {}
        for setting, found in oracle.items():
            base = evaluations[(BASE_METHOD, setting)]["summary"]["outcomes"]
            for name, row in found["rows"].items():
                summary = success_summary(row["successes"])
                paired = mcnemar_exact(summary["outcomes"], base[: len(summary["outcomes"])])
                entry = rows.setdefault(
                    name,
                    {
                        "label": oracle_row_label(name),
                        "oracle": {**ORACLE_ROWS, **MC_ROWS}[name.partition("@")[0]].rank_by != "learned",
                    },
                )
                entry[setting] = {
                    **summary,
                    "mcnemar_p_vs_base": paired["p_value"],
                    "won_vs_base": paired["a_only"],
                    "lost_vs_base": paired["b_only"],
                }
                entry["diagnostics" if setting == "ood" else f"diagnostics_{setting}"] = row["diagnostics"]
        return rows

    def assemble(
        self,
        demos: dict,
        tuning: dict,
        evaluations: dict,
        calibration: dict | None = None,
        oracle: dict[str, dict] | None = None,
        wm_variants: dict[str, Any] | None = None,
        value: dict[str, Any] | None = None,
        mc_setup: dict[str, Any] | None = None,
        retrieval: dict[str, Any] | None = None,
    ) -> BenchResults:
        """``results.json`` (``schema.BenchResults``, checked before it is returned)."""
        # Per method: success, and along its own test rollouts the world model's one-step error on the
        # chunks it ran and the nearest-expert distance of the states it visited.
        methods: dict[str, dict[str, Any]] = {}
        own_rollouts: dict[str, dict[str, Any]] = {}
        for (method, setting), evaluation in evaluations.items():
            label = METHODS[method].label
            methods.setdefault(method, {"label": label})[setting] = evaluation["summary"]
            own_rollouts.setdefault(method, {"label": label})[setting] = {
                "one_step_mse": evaluation["latent_mse_one_step"]["open_loop"],
                "visited_distance": evaluation["visited_distance"],
                "phases": evaluation["phases"],
            }
        base_ood = evaluations[(BASE_METHOD, "ood")]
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
        sources = {setting: (BASE_METHOD, setting) for setting in ("id", "ood")}
        if (ROLLOUT_WM_METHOD, "ood") in evaluations:
            sources["ood_rollout_wm"] = (ROLLOUT_WM_METHOD, "ood")
        for kind in ("latent_mse", "latent_mse_one_step"):
            table = {}
            for row, source in sources.items():
                evaluation = evaluations[source]
                entry = table[row] = {**evaluation[kind], "episodes": len(self.test_seeds)}
                # Beside the measured rollout reduction: what white residuals would give with this L.
                row_gain, chunks = evaluation["guidance"]["feedback_gain"], entry.get("chunks_per_episode")
                if kind == "latent_mse" and chunks and any(chunks) and not isinstance(row_gain, str):
                    gain_dt = np.asarray(row_gain, dtype=np.float64) * evaluation["feedback_dt"]
                    entry["white_residual_reduction"] = white_residual_reduction(gain_dt, chunks)
            mse_tables[kind] = table
        # The calibrated gain's one-step error along the same Base rollouts (unguided, so exact).
        calibrated = {
            setting: {**entry, "episodes": len(self.test_seeds)}
            for setting in ("id", "ood")
            if (entry := evaluations[(BASE_METHOD, setting)]["latent_mse_one_step_calibrated"])
        }
        mse_tables["latent_mse_one_step_calibrated"] = calibrated or None
        results = {
            "schema_version": SCHEMA_VERSION,
            "task": self.task,
            "preset": self.preset_name,
            "regime": self.regime(demos),
            "command": self.command,
            "versions": package_versions(),
            "config": {
                "preset": self.preset.__dict__,
                "env": {
                    k: {
                        "task": str(v.task),
                        "joint_noise_std": v.joint_noise_std,
                        "obs_type": v.obs_type,
                        "scene": v.scene,
                    }
                    for k, v in self.envs.items()
                },
                "demos": demos,
            },
            "seeds": {"validation": self.validation_seeds, "test": self.test_seeds},
            "calibration": calibration,
            "tuning": tuning,
            "methods": methods,
            **mse_tables,
            "controllability": {"weights": base_ood["controllability"]},
            "trajectory": {
                k: trajectory[k] for k in ("ground_truth", *TRAJECTORY_PREDICTIONS) if k in trajectory
            },
            "residual": residual,
            "diagnostics": self.diagnostics(evaluations),
            "own_rollouts": own_rollouts,
            "oracle": self.oracle_results(oracle, evaluations) if oracle else None,
            "oracle_config": {
                "candidates": self.preset.oracle_candidates,
                "candidate_noise": self.preset.oracle_candidate_noise,
                "episodes": len(self.oracle_seeds),
                "settings_from": "ours",
                # Base on the same (first) test episodes as the oracle rows, per split.
                "base": {
                    s: success_summary(
                        evaluations[(BASE_METHOD, s)]["summary"]["outcomes"][: len(self.oracle_seeds)]
                    )
                    for s in oracle
                },
                "state_copy_max_deviation": max(o["state_copy_max_deviation"] for o in oracle.values()),
                "mc": mc_setup,
            }
            if oracle
            else None,
            "wm_variants": wm_variants,
            "value": value,
            "stage_seconds": self.stages.durations,
            "analysis": None,  # the command line's --analysis
            "retrieval": retrieval,
        }
        return check_results(results, "the assembled results")
