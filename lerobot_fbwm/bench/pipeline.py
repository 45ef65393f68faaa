"""The benchmark pipeline: demos -> train -> (rollout baselines) -> tune -> evaluate -> report.

The run is one declared list of stages (``Benchmark.declared_stages``; the studies of ``bench/studies/``
declare their own groups in it: decomposition and Monte-Carlo rows, world-model variants, the value):
each names the preset fields and the upstream stages it reads, and writes ``stages/<name>.json`` in the
output directory when it finishes. A re-run skips a finished stage whose inputs are unchanged and re-runs
one whose inputs changed, with everything downstream of it (``bench/stages.py``), so an interrupted
benchmark resumes where it stopped and a changed flag never leaves a stale row behind.
"""

from __future__ import annotations

import dataclasses
import platform
import shutil
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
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
from lerobot_fbwm.bench.presets import (
    CALIBRATION_SEED,
    DEMO_SEED,
    ONLINE_SEED,
    ROLLOUT_SEED,
    TEST_SEED,
    VALIDATION_SEED,
    VALUE_SEED,
    WORLD_MODEL_DATA_SEED,
    BenchPreset,
    task_observations,
    task_spec,
)
from lerobot_fbwm.bench.schema import SCHEMA_VERSION, BenchResults, check_results
from lerobot_fbwm.bench.stages import (
    BASE_STAGES,
    EVAL_FIELDS,
    RETRAIN_FIELDS,
    TRAIN_FIELDS,
    TUNE_FIELDS,
    PresetView,
    Stage,
    StageRunner,
)
from lerobot_fbwm.bench.stats import (
    mcnemar_exact,
    mse_reduction,
    residual_bound,
    success_summary,
    white_residual_reduction,
)
from lerobot_fbwm.bench.studies.oracle_stages import OracleStages
from lerobot_fbwm.bench.studies.rows import MC_ROWS, ORACLE_ROWS, oracle_row_label
from lerobot_fbwm.bench.studies.value_rows import ValueStages
from lerobot_fbwm.bench.studies.world_model_variants import ONLINE_UNPERTURBED_SHARE, WorldModelVariantStages
from lerobot_fbwm.bench.training import training_seed
from lerobot_fbwm.bench.training_runs import calibrate_on_demos, train_policy
from lerobot_fbwm.bench.tuning import coordinate_search, search_size
from lerobot_fbwm.policy.configuration_fbwm import STRENGTH_FIELD
from lerobot_fbwm.policy.value import SUCCESS_FEATURE
from lerobot_fbwm.sim.envs.phases import phase_classifier
from lerobot_fbwm.sim.rollouts import (
    TRAJECTORY_PREDICTIONS,
    EpisodeBatchResult,
    PolicyEvaluator,
    RolloutRecorder,
)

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
    task: str,
    joint_noise_std: float,
    image_size: int | None = None,
    scene: str | None = None,
    episode_length: int | None = None,
):
    """The env config of a bench task; ``image_size`` replaces an image task's camera size, ``scene`` the
    task's default scene, ``episode_length`` its episode cap."""
    from lerobot.envs.configs import EnvConfig

    spec = task_spec(task)
    env_cls = EnvConfig.get_choice_class(spec.pop("type"))
    if image_size is not None and task_observations(task) == "images":
        spec["image_size"] = image_size
    if scene is not None:
        spec["scene"] = scene
    if episode_length is not None:
        spec["episode_length"] = episode_length
    return env_cls(**spec, joint_noise_std=joint_noise_std)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("torch", "lerobot", "mujoco", "gymnasium", "gymnasium-robotics", "lerobot_policy_fbwm"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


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
    from lerobot_fbwm.policy.feedback_gain import one_step_errors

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
        unknown = sorted(set(preset.mc_rows) - set(MC_ROWS))
        if preset.mc_oracle and (unknown or not preset.mc_rows):
            raise ValueError(
                f"--mc_rows={list(preset.mc_rows)} needs one or more of {sorted(MC_ROWS)}"
                + (f" ({', '.join(unknown)} is not one)" if unknown else "")
                + "; --mc_oracle=false leaves the Monte-Carlo rows out."
            )
        # Every policy env the bench makes (calibration, tuning, evaluation, oracle, Monte-Carlo and value
        # rows) is one of these two, and the experts' is the ID one uncapped, so the scene and the OOD sigma
        # reach them all.
        self.envs = {
            setting: make_env_config(task, noise, preset.image_size, preset.scene, preset.episode_length)
            for setting, noise in (("id", 0.0), ("ood", preset.ood_joint_noise_std))
        }
        # The scripted expert's env: the ID one at the task's own episode cap (a capped demo would end
        # before the expert succeeds).
        self.expert_env = dataclasses.replace(self.envs["id"], episode_length=None)
        self.phase_classifier = phase_classifier(spec["type"], spec["task"])
        self.methods = methods_to_run(preset.rollout_baselines)
        self.oracle_stages = OracleStages(self)
        self.wm_variant_stages = WorldModelVariantStages(self)
        self.value_stages = ValueStages(self)
        self.stages = StageRunner(
            self.output_dir, self.declared_stages(), self.context(), preset, self.reading
        )

    # The seeds follow from the preset (read through a stage's ``PresetView``, so they enter its inputs).
    @property
    def validation_seeds(self) -> list[int]:
        return list(range(VALIDATION_SEED, VALIDATION_SEED + self.preset.validation_episodes))

    @property
    def test_seeds(self) -> list[int]:
        return list(range(TEST_SEED, TEST_SEED + self.preset.eval_episodes))

    @property
    def oracle_seeds(self) -> list[int]:
        return self.test_seeds[: self.preset.oracle_episodes or self.preset.eval_episodes]

    @property
    def mc_seeds(self) -> list[int]:
        return self.test_seeds[: self.preset.mc_episodes or len(self.oracle_seeds)]

    def context(self) -> dict[str, Any]:
        """What every stage reads besides its preset fields and upstream records, part of every stage's
        inputs: the task, its env configs (scene, joint noise, camera size, ...) and the seed ranges."""
        return {
            "task": self.task,
            "envs": {s: {"type": c.type, **dataclasses.asdict(c)} for s, c in self.envs.items()},
            "seeds": {
                "demo": DEMO_SEED,
                "rollout": ROLLOUT_SEED,
                "calibration": CALIBRATION_SEED,
                "world_model_data": WORLD_MODEL_DATA_SEED,
                "online": ONLINE_SEED,
                "online_unperturbed_share": ONLINE_UNPERTURBED_SHARE,
                "value": VALUE_SEED,
                "validation": VALIDATION_SEED,
                "test": TEST_SEED,
            },
        }

    @contextmanager
    def reading(self, view: PresetView) -> Iterator[None]:
        """Inside the block the bench's preset is ``view`` (a stage's declared fields)."""
        full, self.preset = self.preset, view
        try:
            yield
        finally:
            self.preset = full

    def stage_plan(self) -> list[str]:
        """The stages this run runs, in order (``declared_stages``, the enabled ones): the progress total."""
        return self.stages.plan

    def declared_stages(self) -> list[Stage]:
        """Every stage of the bench, in the order it runs, with what it reads and whether it runs here."""
        p = self.preset
        # The base policy's training data.
        data = "merge_wm_data" if p.wm_data_episodes else "collect_demos"
        demos, tuning = "collect_demos", "tune_guidance"
        stages = [
            Stage(demos, lambda r: self.collect_demos(), ("num_demos", "demo_style")),
            Stage(
                "collect_wm_data",
                lambda r: self.collect_world_model_data(r[demos]),
                ("wm_data_episodes", "wm_data_noise"),
                (demos,),
                enabled=bool(p.wm_data_episodes),
            ),
            Stage(
                "merge_wm_data",
                lambda r: self.merge_world_model_data(r[demos], r["collect_wm_data"]),
                after=(demos, "collect_wm_data"),
                enabled=bool(p.wm_data_episodes),
            ),
            Stage("train_fbwm", lambda r: self.train_base(r[data]), TRAIN_FIELDS, (data,)),
            Stage(
                "calibrate_own_rollouts",
                lambda r: self.calibrate_own_rollouts(r["train_fbwm"]),
                ("calibration_episodes", "eval_batch_size"),
                ("train_fbwm",),
            ),
            *self.rollout_baseline_stages(),
            Stage(tuning, lambda r: self.tune(r["train_fbwm"]), TUNE_FIELDS, BASE_STAGES),
        ]
        for method in self.methods:
            checkpoint = self.checkpoint_stages(method)
            for setting in ("id", "ood"):
                stages.append(
                    Stage(
                        f"eval_{method.name}_{setting}",
                        lambda r, m=method, c=checkpoint[0], s=setting: self.evaluate_method(
                            r[c], m, r[tuning]["methods"][m.settings_from]["chosen"], s
                        ),
                        EVAL_FIELDS,
                        (*checkpoint, tuning),
                    )
                )
        # The studies' stage groups (bench/studies/): each declares its stages and the fields they read.
        stages += self.oracle_stages.stages()
        stages += self.wm_variant_stages.stages(data)
        stages += self.oracle_stages.retrieval_stages()
        stages += self.value_stages.stages()
        stages += self.oracle_stages.mc_stages()
        # After the Monte-Carlo rows: the longest stages come last.
        return stages + self.value_stages.baseline_stages()

    def checkpoint_stages(self, method: Method) -> tuple[str, ...]:
        """The stages that make ``method``'s checkpoint, the one whose result is its path first."""
        if method.checkpoint == BASE_CHECKPOINT:
            return BASE_STAGES
        calibrated = (f"calibrate_{method.name}",) if method.retraining.calibrate_on_demos else ()
        return (f"train_{method.name}", *calibrated)

    def rollout_baseline_stages(self) -> list[Stage]:
        """The rollout-data baselines (``--rollout_baselines``): rollouts of the base policy's intermediate
        checkpoints, the augmented data sets, each baseline's training and its demo-only memory."""
        enabled = bool(self.preset.rollout_baselines)
        baselines = rollout_baselines()
        merges = {
            which: stage
            for which, stage in MERGE_STAGES.items()
            if any(m.retraining.data == which for m in baselines)
        }
        stages = [
            Stage(
                "record_rollouts",
                lambda r: self.record_rollouts(self.intermediate_checkpoints(r["train_fbwm"])),
                ("rollout_checkpoints", "rollout_episodes", "eval_batch_size"),
                BASE_STAGES,
                enabled,
            ),
            *(
                Stage(
                    stage,
                    lambda r, which=which: self.merge(r["collect_demos"], r["record_rollouts"], which),
                    after=("collect_demos", "record_rollouts"),
                    enabled=enabled,
                )
                for which, stage in merges.items()
            ),
        ]
        # Each baseline starts from the final base checkpoint (policy and world model) and trains
        # `retrain_steps` more on its augmented set, so it never gets less training than Base.
        stages += [
            Stage(
                f"train_{m.name}",
                lambda r, m=m: self.train_baseline(m, r[MERGE_STAGES[m.retraining.data]], r["train_fbwm"]),
                RETRAIN_FIELDS,
                (MERGE_STAGES[m.retraining.data], *BASE_STAGES),
                enabled,
            )
            for m in baselines
        ]
        # Guidance pulls towards *expert* latents: rebuild those memories from the demos alone.
        stages += [
            Stage(
                f"calibrate_{m.name}",
                lambda r, m=m: calibrate_on_demos(r[f"train_{m.name}"], r["collect_demos"]),
                after=(f"train_{m.name}", "collect_demos"),
                enabled=enabled and m.retraining.calibrate_on_demos,
            )
            for m in baselines
        ]
        return stages

    # ---------------------------------------------------------------- stages
    def _collect(self, name: str, episodes: int, seed: int, **options: Any) -> tuple[str, Path, Any]:
        """One scripted-expert collection in the ID env into ``data/<name>`` (replaced if it exists)."""
        from lerobot_fbwm.sim.collection import collect

        root = self.output_dir / "data" / name
        if root.exists():
            shutil.rmtree(root)
        repo_id = f"local/bench_{name}"
        summary = collect(
            self.expert_env,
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
        from lerobot_fbwm.sim.rollouts import calibrate_checkpoint_on_rollouts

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
            "guided_denoising_steps": list(p.guided_denoising_steps),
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
            # Episodes per task phase reached (sim/envs/phases.py); None for a task without object states.
            "phases": dict(Counter(result.phases)) if result.phases else None,
            # Mean nearest-expert distance of the latents observed inside the episodes (any method).
            "visited_distance": float(np.mean(result.visited_distances))
            if result.visited_distances
            else None,
        }

    # ---------------------------------------------------------------- the whole run
    def run(self) -> dict[str, Any]:
        """Every stage, each ``lerobot-train`` run with the preset's ``train_seed`` (``training_seed``)."""
        with training_seed(self.preset.train_seed):
            return self._run()

    def _run(self) -> dict[str, Any]:
        p, results = self.preset, self.stages.run_all()
        evaluations = {
            (m.name, setting): results[f"eval_{m.name}_{setting}"]
            for m in self.methods
            for setting in ("id", "ood")
        }
        variants = self.wm_variant_stages.summaries(results)
        oracle, mc_setup, retrieval = self.oracle_stages.assemble(results, variants)
        value = self.value_stages.assemble(results) if p.value_episodes else None
        return self.assemble(
            results["collect_demos"],
            results["tune_guidance"],
            evaluations,
            results["calibrate_own_rollouts"],
            oracle,
            wm_variants=variants or None,
            value=value,
            mc_setup=mc_setup,
            retrieval=retrieval,
        )

    def train_base(self, data: dict[str, Any]) -> str:
        """The base policy's ``lerobot-train`` run on its training data (the demos, or the demos and the
        world-model-only episodes after them)."""
        p = self.preset
        flags = []
        if "world_model_only_from_episode" in data:
            flags = [f"--policy.world_model_only_from_episode={data['world_model_only_from_episode']}"]
        dataset = (data["repo_id"], Path(data["root"]))
        return str(train_policy(dataset, self.output_dir / "train" / "fbwm", p.train_steps, p, flags))

    def intermediate_checkpoints(self, final: str) -> list[str]:
        """The first ``rollout_checkpoints`` saves of the base run before the final one
        (bench/training_runs.py); the final one where there are none."""
        saved = checkpoint_dirs(self.output_dir / "train" / "fbwm")[:-1][: self.preset.rollout_checkpoints]
        return [str(c) for c in saved] or [final]

    def train_baseline(self, method: Method, data: dict[str, Any], final: str) -> str:
        """A rollout-data baseline: the final base checkpoint (policy and world model) trained
        ``retrain_steps`` more on its augmented data set."""
        p = self.preset
        extra = [
            f"--policy.base_policy_path={final}",
            "--policy.load_base_world_model=true",
            *method.retraining.flags,
        ]
        out = self.output_dir / "train" / method.name
        dataset = (data["repo_id"], Path(data["root"]))
        return str(train_policy(dataset, out, p.retrain_steps or p.train_steps, p, extra))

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
                        "episode_length": v.max_episode_steps,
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
