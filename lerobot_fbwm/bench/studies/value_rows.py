"""The learned success value in the bench: its rollout data, its training, its calibration and its rows.

Per value variant (``VALUE_VARIANTS``: which starts its rollouts saw) the stages are: the base policy's
unguided rollouts on their own seeds (never validation or test seeds), merged after the demos; a
``lerobot-train`` run of the value head alone (policy and world model frozen, the checkpoint's expert
memory kept); the value's calibration on the Base test rollouts it never saw; and its rows, ranked
like every other row against Base on the same test seeds:

* ``rank_value`` / ``rank_value_wide``: sample-and-rank by -V of the predicted latent, over the
  policy's own N samples / one sample and N - 1 noisy copies;
* ``ours_value``: Ours' feedback guidance with ``energy=value``, tuned on the validation seeds;
* ``filtered_bc`` / ``rollout_guidance``: the rollout-data baselines retrained on the same rollouts.
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_fbwm.bench.methods import METHODS, STRENGTH, Method, guidance_for
from lerobot_fbwm.bench.presets import VALUE_SEED
from lerobot_fbwm.bench.stages import (
    BASE_STAGES,
    EVAL_FIELDS,
    RETRAIN_FIELDS,
    TUNE_FIELDS,
    Stage,
    StudyStages,
)
from lerobot_fbwm.bench.stats import mcnemar_exact, success_summary
from lerobot_fbwm.bench.studies.online_world_model import record_guided_rollouts
from lerobot_fbwm.bench.studies.oracle import auroc, oracle_guidance
from lerobot_fbwm.bench.studies.oracle_stages import ORACLE_FIELDS
from lerobot_fbwm.bench.studies.retrieval import goal_layout, goal_mismatch
from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS, VALUE_VARIANTS, ValueVariant
from lerobot_fbwm.bench.training_runs import calibrate_on_demos, train_policy
from lerobot_fbwm.policy.value import EpisodeOutcomes, calibration
from lerobot_fbwm.sim.rollouts import PolicyEvaluator, episode_latents

# Seeds of the value's rollouts: one block per split, disjoint from every other range (presets.py).
VALUE_SPLIT_OFFSET = {"id": 0, "ood": 5_000}

# The value rows: sample-and-rank over the decomposition's two candidate sets, and Ours with the value.
RANK_VALUE_ROWS = {
    "rank_value": ORACLE_ROWS["rank_wm"],
    "rank_value_wide": ORACLE_ROWS["rank_wm_wide"],
    "rank_value_h2": ORACLE_ROWS["rank_wm"],
}
# Imagined chunks before V is read (value_horizon_chunks), where a row has them: the outcome of a chunk
# may show only later, as GPC's and FOREWARN's horizons assume.
VALUE_HORIZON_CHUNKS = {"rank_value_h2": 2}
OURS_VALUE = Method(
    "ours_value",
    "Ours + value (energy = -V, tuned)",
    {"guidance": "feedback", "energy": "value"},
    tuned_fields=(STRENGTH, "guided_denoising_steps", "feedback_gain"),
)
VALUE_ROW_LABELS = {
    "rank_value": "policy's N samples, learned value",
    "rank_value_wide": "1 sample + N-1 noisy copies, learned value",
    "rank_value_h2": "policy's N samples, learned value after 2 imagined chunks",
    "ours_value": OURS_VALUE.label,
    "filtered_bc": "Filtered BC on the value's rollouts",
    "rollout_guidance": "Rollout guidance on the value's rollouts",
}
VALUE_BASELINES = ("filtered_bc", "rollout_guidance")
# The value's perfect-model row: the policy's own samples ranked by V of the simulator's next latent (a
# one-chunk world model without error), on the oracle seeds. Beside rank_value it tells whether the value
# or the world model's prediction is what fails to rank a decision's candidates.
VALUE_ORACLE_ROW = "rank_value_oracle"
VALUE_ROW_LABELS[VALUE_ORACLE_ROW] = "policy's N samples, learned value of the true next latent (oracle)"


def value_row_label(name: str) -> str:
    """``rank_value@mixed`` -> its label with the variant's."""
    row, _, variant = name.partition("@")
    return f"{VALUE_ROW_LABELS[row]} [{VALUE_VARIANTS[variant].label}]"


def value_guidance(
    row: str, settings: Mapping[str, Any], num_candidates: int, candidate_noise: float
) -> dict:
    """Sample-and-rank by the value (no gradient guidance), on top of Ours' tuned settings."""
    return {
        **oracle_guidance(RANK_VALUE_ROWS[row], settings, num_candidates, candidate_noise),
        "energy": "value",
        "value_horizon_chunks": VALUE_HORIZON_CHUNKS.get(row, 0),
    }


def success_to_go(success: bool, last_step: int, chunk: int, discount: float, num_chunks: int) -> list[float]:
    """The value's training target (``EpisodeOutcomes.targets``) at each chunk start 0, T_a, .. of one
    episode whose success, if any, came at ``last_step``."""
    outcomes = EpisodeOutcomes(torch.tensor([last_step if success else -1]))
    starts = torch.arange(num_chunks) * chunk
    return outcomes.targets(torch.zeros_like(starts), starts, discount, chunk).double().tolist()


def value_calibration(
    checkpoint: Path,
    env_config: Any,
    seeds: list[int],
    batch_size: int,
    goals: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """The value on the unguided policy's own test rollouts (held out from its training): V at every
    chunk start against the realised success-to-go (Brier, reliability), the AUROC of V(z_0) for
    failure, the rollouts' outcomes (Base's, since the policy is Base's) and, where the task has a goal
    (``goals``: ``goal_layout``), ``goal_mismatch`` of the visited latents."""
    evaluator = PolicyEvaluator(checkpoint, {"eval": env_config}, batch_size)
    policy = evaluator.policy
    cfg = policy.config
    if policy.value is None:
        raise ValueError(f"{checkpoint} has no success value to calibrate.")
    predicted, realised, start_values, successes, visited = [], [], [], [], []
    try:
        evaluator.policy.configure_guidance(guidance="off")
        for batch_seeds, data, last_step in evaluator.rollout_batches("eval", seeds):
            history = policy.observer.history
            for b in range(len(batch_seeds)):
                success = bool(data["success"][b, : last_step[b] + 1].any())
                latents = episode_latents(history, b, int(last_step[b]), cfg.n_action_steps)
                visited.append(latents)
                with torch.no_grad():
                    values = policy.value(latents).double().cpu().numpy()
                targets = success_to_go(
                    success, int(last_step[b]), cfg.n_action_steps, cfg.value_discount, len(values)
                )
                predicted += values.tolist()
                realised += targets
                start_values.append(float(values[0]))
                successes.append(success)
    finally:
        evaluator.close()
    return {
        "episodes": len(successes),
        "successes": successes,
        "calibration": calibration(predicted, realised),
        "start_value_calibration": calibration(start_values, [float(s) for s in successes]),
        "auroc_failure_start_value": auroc([-v for v in start_values], [not s for s in successes]),
        "goal_mismatch": None
        if goals is None or policy.expert_memory.is_empty
        else goal_mismatch(torch.cat(visited), policy.expert_memory, *goals),
    }


def paired_entry(successes: list[bool], base_outcomes: list[int]) -> dict[str, Any]:
    summary = success_summary(successes)
    paired = mcnemar_exact(summary["outcomes"], base_outcomes[: len(summary["outcomes"])])
    return {
        **summary,
        "mcnemar_p_vs_base": paired["p_value"],
        "won_vs_base": paired["a_only"],
        "lost_vs_base": paired["b_only"],
    }


class ValueStages(StudyStages):
    """The value's stages of one ``Benchmark`` run: declared by ``stages`` and ``baseline_stages`` (the
    pipeline runs them in its list), their results read by ``assemble``."""

    def __init__(self, bench: Any):
        super().__init__(bench)
        # The variants this run has (--value_variants), fixed when the run's stages are declared.
        self.variants = [VALUE_VARIANTS[name] for name in bench.preset.value_variants]

    # ------------------------------------------------------------------ data
    def record(self, checkpoint: str) -> dict[str, Any]:
        """Unguided rollouts of the base checkpoint, failures kept, one dataset per split of starts."""
        found: dict[str, Any] = {}
        for setting, offset in VALUE_SPLIT_OFFSET.items():
            first = VALUE_SEED + offset
            seeds = list(range(first, first + self.preset.value_episodes))
            recorded = record_guided_rollouts(
                Path(checkpoint),
                [(self.bench.envs[setting], seeds)],
                {"guidance": "off"},
                f"local/bench_value_rollouts_{setting}",
                self.bench.output_dir / "data" / f"value_rollouts_{setting}",
                self.preset.eval_batch_size,
                progress=self.bench.progress,
            )
            found[setting] = {
                **{k: recorded[k] for k in ("repo_id", "root", "episodes", "successes")},
                "seeds": [seeds[0], seeds[-1]],
            }
        return found

    def merge(self, demos: dict, rollouts: dict, variant: ValueVariant, successes_only: bool = False) -> dict:
        """Demos first, then the variant's rollouts (all of them, or the successful ones)."""
        from lerobot.datasets.dataset_tools import delete_episodes
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        sources = [LeRobotDataset(demos["repo_id"], root=demos["root"])]
        for setting in variant.settings:
            part = rollouts[setting]
            dataset = LeRobotDataset(part["repo_id"], root=part["root"])
            if successes_only:
                failed = self._failed_episodes(dataset)
                if len(failed) == dataset.meta.total_episodes:
                    continue
                if failed:
                    root = self.bench.output_dir / "data" / f"value_successes_{variant.name}_{setting}"
                    if root.exists():
                        shutil.rmtree(root)
                    dataset = delete_episodes(
                        dataset, failed, output_dir=root, repo_id=f"{part['repo_id']}_successes"
                    )
            sources.append(dataset)
        name = f"value_{'successes' if successes_only else 'all'}_{variant.name}"
        return {**self.bench._merged(name, sources), "demo_episodes": sources[0].meta.total_episodes}

    @staticmethod
    def _failed_episodes(dataset: Any) -> list[int]:
        from lerobot_fbwm.policy.value import SUCCESS_KEY

        columns = dataset.hf_dataset.select_columns(["episode_index", "index", SUCCESS_KEY])
        outcomes = EpisodeOutcomes.from_columns(
            columns["episode_index"], columns["index"], columns[SUCCESS_KEY]
        )
        return [int(e) for e in torch.nonzero(~outcomes.succeeded).flatten()]

    # ------------------------------------------------------------------ training
    def train(self, checkpoint: str, data: dict, variant: ValueVariant) -> str:
        """The value head alone (policy and world model frozen, loaded from ``checkpoint``), then the
        checkpoint's own expert memory (same encoder: the same latents, gate and gain)."""
        from lerobot_fbwm.bench.training import train_world_model
        from lerobot_fbwm.policy.expert_memory import EXPERT_MEMORY_FILE

        p = self.preset
        trained = train_world_model(
            Path(checkpoint),
            (data["repo_id"], Path(data["root"])),
            self.bench.output_dir / "train" / f"value_{variant.name}",
            p.value_steps,
            p.batch_size,
            data["demo_episodes"],
            load_world_model=True,
            overrides={"value_head": True, "freeze_world_model": True, "memory_on_save": False},
        )
        shutil.copy(Path(checkpoint) / EXPERT_MEMORY_FILE, trained / EXPERT_MEMORY_FILE)
        return str(trained)

    # ------------------------------------------------------------------ rows
    def evaluate(self, checkpoint: str, name: str, guidance: dict, setting: str) -> dict[str, Any]:
        """One value row's test episodes of ``setting`` (``Benchmark.evaluate_method``)."""
        method = Method(name, VALUE_ROW_LABELS[name.partition("@")[0]], guidance, tuning_source="ours")
        return self.bench.evaluate_method(checkpoint, method, {}, setting)

    def tune_ours_value(self, checkpoint: str) -> dict[str, Any]:
        evaluator = PolicyEvaluator(
            Path(checkpoint), {"ood": self.bench.envs["ood"]}, self.preset.eval_batch_size
        )
        try:
            return self.bench.tune_method(evaluator, OURS_VALUE)
        finally:
            evaluator.close()

    def rank_guidance(self, row: str, tuning: Mapping[str, Any]) -> dict:
        """A rank row's guidance (``value_guidance``) on Ours' tuned settings (``tune_guidance``'s);
        ``VALUE_ORACLE_ROW`` ranks rank_value's candidates by the simulator."""
        p = self.preset
        ours = tuning["methods"]["ours"]["chosen"]
        return value_guidance(row, ours, p.oracle_candidates, p.oracle_candidate_noise)

    # ------------------------------------------------------------------ the declared stages
    def stages(self) -> list[Stage]:
        """The value's data, training, calibration and rows (``value_episodes`` > 0), in order: the rollouts,
        then per variant its merge, training, two calibrations, the rank rows (``RANK_VALUE_ROWS``), the
        perfect-model row and Ours + value (tune, two evaluations), two evaluations a row."""
        enabled, demos, tuning = bool(self.preset.value_episodes), "collect_demos", "tune_guidance"
        rank_fields = (*EVAL_FIELDS, "oracle_candidates", "oracle_candidate_noise")
        stages = [
            Stage(
                "record_value_rollouts",
                lambda r: self.record(r[BASE_STAGES[0]]),
                ("value_episodes", "eval_batch_size"),
                BASE_STAGES,
                enabled,
            )
        ]
        for variant in self.variants:
            v, merged, trained = (
                variant.name,
                f"merge_value_all_{variant.name}",
                f"train_value_{variant.name}",
            )
            stages += [
                Stage(
                    merged,
                    lambda r, variant=variant: self.merge(r[demos], r["record_value_rollouts"], variant),
                    after=(demos, "record_value_rollouts"),
                    enabled=enabled,
                ),
                Stage(
                    trained,
                    lambda r, variant=variant, merged=merged: self.train(
                        r[BASE_STAGES[0]], r[merged], variant
                    ),
                    ("value_steps", "batch_size", "train_seed"),
                    (merged, *BASE_STAGES),
                    enabled,
                ),
            ]
            stages += [
                Stage(
                    f"value_calibration_{v}_{setting}",
                    lambda r, trained=trained, s=setting: value_calibration(
                        Path(r[trained]),
                        self.bench.envs[s],
                        self.bench.test_seeds,
                        self.preset.eval_batch_size,
                        goal_layout(self.bench.envs[s], r[demos]),
                    ),
                    EVAL_FIELDS,
                    (trained, demos),
                    enabled,
                )
                for setting in ("id", "ood")
            ]
            stages += [
                Stage(
                    f"eval_{row}@{v}_{setting}",
                    lambda r, trained=trained, row=row, v=v, s=setting: self.evaluate(
                        r[trained], f"{row}@{v}", self.rank_guidance(row, r[tuning]), s
                    ),
                    rank_fields,
                    (trained, tuning),
                    enabled,
                )
                for row in RANK_VALUE_ROWS
                for setting in ("id", "ood")
            ]
            stages += [
                Stage(
                    f"oracle_value@{v}_{setting}",
                    lambda r, trained=trained, s=setting: self.bench.oracle_stages.evaluate(
                        r[trained], self.rank_guidance("rank_value", r[tuning]), s, rows=("rank_oracle",)
                    ),
                    ORACLE_FIELDS,
                    (trained, tuning),
                    enabled,
                )
                for setting in ("id", "ood")
            ]
            tuned = f"tune_ours_value@{v}"
            stages.append(
                Stage(
                    tuned,
                    lambda r, trained=trained: self.tune_ours_value(r[trained]),
                    TUNE_FIELDS,
                    (trained,),
                    enabled,
                )
            )
            stages += [
                Stage(
                    f"eval_ours_value@{v}_{setting}",
                    lambda r, trained=trained, tuned=tuned, v=v, s=setting: self.evaluate(
                        r[trained],
                        f"ours_value@{v}",
                        guidance_for(OURS_VALUE, r[tuned]["chosen"]),
                        s,
                    ),
                    EVAL_FIELDS,
                    (trained, tuned),
                    enabled,
                )
                for setting in ("id", "ood")
            ]
        return stages

    def baseline_stages(self) -> list[Stage]:
        """Filtered BC and Rollout guidance retrained on each variant's rollouts (``value_baselines``), in
        order: per variant and baseline its merge (Rollout guidance trains on the variant's own merge),
        its training from the final base checkpoint, its calibration on the demos where the method has
        one, and two evaluations."""
        p = self.preset
        enabled, demos = bool(p.value_episodes and p.value_baselines), "collect_demos"
        stages = []
        for variant in self.variants:
            for name in VALUE_BASELINES:
                method = METHODS[name]
                merged = f"merge_value_{method.retraining.data}_{variant.name}"
                if method.retraining.data == "success":
                    stages.append(
                        Stage(
                            merged,
                            lambda r, variant=variant: self.merge(
                                r[demos], r["record_value_rollouts"], variant, successes_only=True
                            ),
                            after=(demos, "record_value_rollouts"),
                            enabled=enabled,
                        )
                    )
                trained = f"train_{name}@{variant.name}"
                stages.append(
                    Stage(
                        trained,
                        lambda r, name=name, variant=variant, merged=merged: self.train_baseline(
                            name, r[BASE_STAGES[0]], r[merged], variant
                        ),
                        RETRAIN_FIELDS,
                        (merged, *BASE_STAGES),
                        enabled,
                    )
                )
                checkpoint = (trained,)
                if method.retraining.calibrate_on_demos:
                    calibrated = f"calibrate_{name}@{variant.name}"
                    stages.append(
                        Stage(
                            calibrated,
                            lambda r, trained=trained: calibrate_on_demos(r[trained], r[demos]),
                            after=(trained, demos),
                            enabled=enabled,
                        )
                    )
                    checkpoint = (trained, calibrated)
                source = "std_guidance" if name == "rollout_guidance" else "ours"
                stages += [
                    Stage(
                        f"eval_{name}@{variant.name}_{setting}",
                        lambda r, name=name, v=variant.name, trained=trained, source=source, s=setting: (
                            self.evaluate(
                                r[trained],
                                f"{name}@{v}",
                                guidance_for(METHODS[name], r["tune_guidance"]["methods"][source]["chosen"]),
                                s,
                            )
                        ),
                        EVAL_FIELDS,
                        (*checkpoint, "tune_guidance"),
                        enabled,
                    )
                    for setting in ("id", "ood")
                ]
        return stages

    def train_baseline(self, name: str, final: str, data: dict, variant: ValueVariant) -> str:
        """A rollout-data baseline's checkpoint, retrained on the variant's rollouts as the bench's own."""
        p = self.preset
        out = self.bench.output_dir / "train" / f"{name}_value_{variant.name}"
        extra = [
            f"--policy.base_policy_path={final}",
            "--policy.load_base_world_model=true",
            *METHODS[name].retraining.flags,
        ]
        dataset = (data["repo_id"], Path(data["root"]))
        return str(train_policy(dataset, out, p.retrain_steps or p.train_steps, p, extra))

    # ------------------------------------------------------------------ results.json's value section
    def row_entry(self, results: Mapping[str, Any], name: str) -> dict[str, Any]:
        """One value row from its two evaluation stages, paired with Base on the same test seeds."""
        entry: dict[str, Any] = {"label": value_row_label(name)}
        for setting in ("id", "ood"):
            found = results[f"eval_{name}_{setting}"]
            entry.setdefault("guidance", found["guidance"])
            entry[setting] = paired_entry(
                [bool(o) for o in found["summary"]["outcomes"]],
                results[f"eval_base_{setting}"]["summary"]["outcomes"],
            )
            if found.get("diagnostics"):
                entry[f"diagnostics_{setting}"] = found["diagnostics"]
        return entry

    def oracle_row_entry(self, results: Mapping[str, Any], variant: str) -> dict[str, Any]:
        """``VALUE_ORACLE_ROW`` of ``variant`` from its two stages, paired with Base."""
        name = f"{VALUE_ORACLE_ROW}@{variant}"
        entry: dict[str, Any] = {
            "label": value_row_label(name),
            "guidance": self.rank_guidance("rank_value", results["tune_guidance"]),
        }
        for setting in ("id", "ood"):
            row = results[f"oracle_value@{variant}_{setting}"]["rows"]["rank_oracle"]
            entry[setting] = paired_entry(
                [bool(o) for o in row["successes"]], results[f"eval_base_{setting}"]["summary"]["outcomes"]
            )
            entry[f"diagnostics_{setting}"] = row["diagnostics"]
        return entry

    def assemble(self, results: Mapping[str, Any]) -> dict[str, Any]:
        """``results["value"]`` from the value's stages (and the baselines' where they ran)."""
        p = self.preset
        rollouts = results["record_value_rollouts"]
        variants: dict[str, Any] = {}
        rows: dict[str, Any] = {}
        oracle_rows: dict[str, Any] = {}
        for variant in self.variants:
            v = variant.name
            variants[v] = {
                "label": variant.label,
                "starts": list(variant.settings),
                "checkpoint": results[f"train_value_{v}"],
                "rollout_episodes": sum(rollouts[s]["episodes"] for s in variant.settings),
                "rollout_successes": sum(rollouts[s]["successes"] for s in variant.settings),
                "held_out": {s: results[f"value_calibration_{v}_{s}"] for s in ("id", "ood")},
            }
            for row in RANK_VALUE_ROWS:
                rows[f"{row}@{v}"] = self.row_entry(results, f"{row}@{v}")
            oracle_rows[f"{VALUE_ORACLE_ROW}@{v}"] = self.oracle_row_entry(results, v)
            rows[f"ours_value@{v}"] = {
                **self.row_entry(results, f"ours_value@{v}"),
                "tuning": results[f"tune_ours_value@{v}"],
            }
        if p.value_baselines:
            for v in (variant.name for variant in self.variants):
                for name in VALUE_BASELINES:
                    rows[f"{name}@{v}"] = self.row_entry(results, f"{name}@{v}")
        return {
            "config": {
                "episodes_per_split": p.value_episodes,
                "seeds": {s: rollouts[s]["seeds"] for s in rollouts},
                "steps": p.value_steps,
                "target": "discounted success-to-go, gamma per control step (value.py)",
            },
            "rollouts": rollouts,
            "variants": variants,
            "rows": rows,
            "oracle_rows": oracle_rows,
        }
