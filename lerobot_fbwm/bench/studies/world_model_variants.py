"""The world-model variants' stages in a bench run: online world-modelling rounds (``online_world_model.py``)
and a K-member ensemble trained with the base policy frozen, each with its own checkpoint and the
decomposition rows ``VARIANT_ROWS`` on it (``<row>@online``, ``<row>@ensemble``). ``WorldModelVariantStages``
declares them with the preset fields each reads; ``summaries`` is results.json's ``wm_variants``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.presets import ONLINE_SEED
from lerobot_fbwm.bench.stages import BASE_STAGES, Stage, StudyStages
from lerobot_fbwm.bench.studies.oracle import oracle_guidance
from lerobot_fbwm.bench.studies.oracle_stages import ORACLE_FIELDS, TUNING, ours_settings
from lerobot_fbwm.bench.studies.rows import ORACLE_ROWS

# The decomposition rows each variant runs with its own checkpoint.
VARIANT_ROWS = ("rank_wm", "rank_wm_wide")
# Its guided rollouts in an online round: this share ID, the rest OOD.
ONLINE_UNPERTURBED_SHARE = 0.5
ONLINE_FIELDS = (
    "oracle_candidates",
    "oracle_candidate_noise",
    "online_rounds",
    "online_episodes",
    "online_steps",
    "batch_size",
    "eval_batch_size",
    "calibration_episodes",
    "train_seed",
)
ENSEMBLE_FIELDS = ("ensemble_members", "ensemble_steps", "train_steps", "batch_size", "train_seed")


class WorldModelVariantStages(StudyStages):
    """The online and ensemble world models of one ``Benchmark`` run and their decomposition rows."""

    def enabled(self) -> dict[str, bool]:
        p = self.preset
        return {"online": bool(p.online_rounds), "ensemble": p.ensemble_members > 1}

    def stages(self, data: str) -> list[Stage]:
        """The variants' stages; ``data``: the stage whose result is the base policy's training data."""
        bench, enabled = self.bench, self.enabled()
        online, ensemble = enabled["online"], enabled["ensemble"]
        stages = [
            Stage(
                "online_wm",
                lambda r: self.online_world_model(
                    r["train_fbwm"],
                    r[data],
                    oracle_guidance(
                        ORACLE_ROWS["rank_wm_wide"],
                        ours_settings(r),
                        self.preset.oracle_candidates,
                        self.preset.oracle_candidate_noise,
                    ),
                ),
                ONLINE_FIELDS,
                (*BASE_STAGES, data, TUNING),
                online,
            ),
            Stage(
                "train_wm_ensemble",
                lambda r: self.train_ensemble(r["train_fbwm"], r[data]),
                ENSEMBLE_FIELDS,
                (*BASE_STAGES, data),
                ensemble,
            ),
            Stage(
                "calibrate_wm_ensemble",
                lambda r: bench.calibrate_own_rollouts(r["train_wm_ensemble"]),
                ("calibration_episodes", "eval_batch_size"),
                ("train_wm_ensemble",),
                ensemble,
            ),
        ]
        stages += [
            Stage(
                f"oracle_online_{setting}",
                lambda r, s=setting: bench.oracle_stages.evaluate(
                    r["online_wm"]["checkpoint"], ours_settings(r), s, VARIANT_ROWS
                ),
                ORACLE_FIELDS,
                ("online_wm", TUNING),
                online,
            )
            for setting in ("id", "ood")
        ]
        stages += [
            Stage(
                f"oracle_ensemble_{setting}",
                lambda r, s=setting: bench.oracle_stages.evaluate(
                    r["train_wm_ensemble"], {**ours_settings(r), **self.ensemble_fields()}, s, VARIANT_ROWS
                ),
                (*ORACLE_FIELDS, "ensemble_penalty", "ensemble_gate"),
                ("train_wm_ensemble", "calibrate_wm_ensemble", TUNING),
                ensemble,
            )
            for setting in ("id", "ood")
        ]
        return stages

    def ensemble_fields(self) -> dict[str, Any]:
        """The guidance fields the ensemble's rows add: its disagreement penalty and gate."""
        return {
            "disagreement_penalty": self.preset.ensemble_penalty,
            "disagreement_gate": self.preset.ensemble_gate,
        }

    def online_world_model(self, checkpoint: str, training_data: dict[str, Any], guidance: dict) -> dict:
        """``lerobot-fbwm-online-wm``'s rounds: rank_wm_wide's guided rollouts on their own seeds (half ID,
        half OOD), each followed by a frozen-policy fine-tune of the world model and the refit of the
        gate and gain on unguided ID rollouts."""
        from lerobot_fbwm.bench.studies.online_world_model import run_online_rounds

        p = self.preset
        return run_online_rounds(
            Path(checkpoint),
            (training_data["repo_id"], Path(training_data["root"])),
            self.bench.envs["ood"],
            guidance,
            self.bench.output_dir / "online_wm",
            rounds=p.online_rounds,
            episodes=p.online_episodes,
            steps=p.online_steps,
            batch_size=p.batch_size,
            first_seed=ONLINE_SEED,
            unperturbed_share=ONLINE_UNPERTURBED_SHARE,
            rollout_batch_size=p.eval_batch_size,
            calibration_episodes=p.calibration_episodes,
            progress=self.bench.progress,
        )

    def train_ensemble(self, checkpoint: str, training_data: dict[str, Any]) -> str:
        """A ``ensemble_members``-member world model trained from scratch with the base policy frozen, on
        the base policy's own training data."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        from lerobot_fbwm.bench.training import demo_episode_count, train_world_model

        p = self.preset
        episodes = LeRobotDatasetMetadata(training_data["repo_id"], root=training_data["root"]).total_episodes
        demo_episodes = demo_episode_count(PreTrainedConfig.from_pretrained(checkpoint), episodes)
        tuned = train_world_model(
            Path(checkpoint),
            (training_data["repo_id"], Path(training_data["root"])),
            self.bench.output_dir / "train" / "wm_ensemble",
            p.ensemble_steps or p.train_steps,
            p.batch_size,
            demo_episodes,
            load_world_model=False,
            overrides={"wm_ensemble_size": p.ensemble_members},
        )
        return str(tuned)

    def summaries(self, results: Mapping[str, Any]) -> dict[str, Any]:
        """What the variants' stages measured (``wm_variants`` in results.json), by variant."""
        p, found = self.preset, {}
        enabled = self.enabled()
        if enabled["online"]:
            found["online"] = results["online_wm"]
        if enabled["ensemble"]:
            found["ensemble"] = {
                "checkpoint": results["train_wm_ensemble"],
                "members": p.ensemble_members,
                "steps": p.ensemble_steps or p.train_steps,
                **self.ensemble_fields(),
                "calibration": results["calibrate_wm_ensemble"],
            }
        return found
