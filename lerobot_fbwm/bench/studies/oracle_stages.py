"""The decomposition study's stages in a bench run: the oracle rows (``bench/studies/oracle.py``) of the base
checkpoint on the oracle seeds, those of each extra expert retrieval (``--oracle_retrievals``) with the
retrieved frame's goal error, and the Monte-Carlo rows. ``OracleStages`` declares them, with the preset
fields each reads, and ``assemble`` turns their records into results.json's ``oracle``, ``oracle_config.mc``
and ``retrieval``; the pipeline places the stage groups in its one list."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.stages import BASE_STAGES, EVAL_FIELDS, Stage, StudyStages
from lerobot_fbwm.bench.studies.oracle import (
    STATE_COPY_TOLERANCE,
    evaluate_mc_rows,
    evaluate_oracle_rows,
    verify_lookahead,
    verify_state_copy,
)
from lerobot_fbwm.bench.studies.rows import MC_ROWS, ORACLE_ROWS
from lerobot_fbwm.sim.rollouts import PolicyEvaluator

# The preset fields of a decomposition stage (on the oracle seeds: the first test seeds) and of a
# Monte-Carlo one.
ORACLE_FIELDS = (*EVAL_FIELDS, "oracle_episodes", "oracle_candidates", "oracle_candidate_noise")
MC_FIELDS = (*ORACLE_FIELDS, "mc_episodes", "mc_rows", "mc_draws", "mc_horizon_chunks")
TUNING = "tune_guidance"


def ours_settings(results: Mapping[str, Any]) -> dict[str, Any]:
    """The guidance settings tuned for Ours (``tune_guidance``'s): those of every ranked row (its beta
    and gain shape the learned energy)."""
    return results[TUNING]["methods"]["ours"]["chosen"]


class OracleStages(StudyStages):
    """The decomposition, retrieval and Monte-Carlo stages of one ``Benchmark`` run."""

    # ------------------------------------------------------------------ declared stages
    def stages(self) -> list[Stage]:
        """Every decomposition row on the base checkpoint, per split."""
        return [
            Stage(
                f"oracle_{setting}",
                lambda r, s=setting: self.evaluate(r["train_fbwm"], ours_settings(r), s),
                ORACLE_FIELDS,
                (*BASE_STAGES, TUNING),
            )
            for setting in ("id", "ood")
        ]

    def retrieval_stages(self) -> list[Stage]:
        """Another expert retrieval: every decomposition row on the base checkpoint with that retrieval,
        then the retrieved frame's goal error with each retrieval."""
        retrievals = self.preset.oracle_retrievals
        stages = [
            Stage(
                f"oracle_{retrieval}_{setting}",
                lambda r, retrieval=retrieval, s=setting: self.evaluate(
                    r["train_fbwm"],
                    {**ours_settings(r), "expert_retrieval": retrieval},
                    s,
                    tuple(ORACLE_ROWS),
                ),
                ORACLE_FIELDS,
                (*BASE_STAGES, TUNING),
            )
            for retrieval in retrievals
            for setting in ("id", "ood")
        ]
        stages.append(
            Stage(
                "retrieval_goal_error",
                lambda r: self.retrieval_goal_error(r["train_fbwm"], r["collect_demos"]),
                (*ORACLE_FIELDS, "oracle_retrievals"),
                (*BASE_STAGES, "collect_demos"),
                bool(retrievals),
            )
        )
        return stages

    def mc_stages(self) -> list[Stage]:
        """The Monte-Carlo rows, on the value checkpoint where there is one: the same policy, and V's
        ranking of the very candidates the lookahead scores."""
        checkpoint = self.mc_checkpoint_stage()
        return [
            Stage(
                f"oracle_mc_{setting}",
                lambda r, s=setting: self.evaluate_mc(r[checkpoint], ours_settings(r), s),
                MC_FIELDS,
                tuple(dict.fromkeys((*BASE_STAGES, checkpoint, TUNING))),
                enabled=self.preset.mc_oracle,
                scratch=self.mc_row_dir(setting),
            )
            for setting in ("id", "ood")
        ]

    def mc_checkpoint_stage(self) -> str:
        """The stage whose checkpoint the Monte-Carlo rows run on: the value's where the run has one."""
        return "train_value_mixed" if self.preset.value_episodes else "train_fbwm"

    # ------------------------------------------------------------------ stage functions
    def evaluate(
        self, checkpoint: str, settings: dict, setting: str, rows: tuple[str, ...] = tuple(ORACLE_ROWS)
    ) -> dict[str, Any]:
        """The decomposition ``rows`` on the oracle seeds of ``setting``, after the state copy's self-check
        on this task (the rows are meaningless unless the copy is exact)."""
        bench, p = self.bench, self.preset
        env_config = bench.envs[setting]
        deviation = verify_state_copy(env_config.make_env, seed=bench.oracle_seeds[0])
        if deviation >= STATE_COPY_TOLERANCE:
            raise RuntimeError(
                f"The simulator-state copy of {bench.task} is not exact (max |obs difference| {deviation:.3g}): "
                "the oracle rows would not measure the true energy."
            )
        evaluator = PolicyEvaluator(Path(checkpoint), {setting: env_config}, p.eval_batch_size)
        try:
            found = evaluate_oracle_rows(
                evaluator,
                setting,
                bench.oracle_seeds,
                settings,
                p.oracle_candidates,
                p.oracle_candidate_noise,
                [ORACLE_ROWS[name] for name in rows],
            )
        finally:
            evaluator.close()
        return {"rows": found, "state_copy_max_deviation": deviation}

    def evaluate_mc(self, checkpoint: str, settings: dict, setting: str) -> dict[str, Any]:
        """The Monte-Carlo rows on the MC seeds of ``setting``, after the lookahead's self-check (in the
        live batch shape it must reproduce the live episodes exactly)."""
        bench, p = self.bench, self.preset
        evaluator = PolicyEvaluator(Path(checkpoint), {setting: bench.envs[setting]}, p.eval_batch_size)
        try:
            check = verify_lookahead(evaluator, setting, bench.mc_seeds[: p.eval_batch_size])
            if not check["exact"]:
                raise RuntimeError(
                    f"The Monte-Carlo lookahead does not reproduce the live rollout on {bench.task} ({check}): "
                    "its rows would not measure the outcome of the candidates."
                )
            rows = evaluate_mc_rows(
                evaluator,
                setting,
                bench.mc_seeds,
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
        written (``Stage.scratch``)."""
        return self.bench.output_dir / "stages" / f"oracle_mc_{setting}.rows"

    def retrieval_goal_error(self, checkpoint: str, demos: dict[str, Any]) -> dict[str, Any] | None:
        """The retrieved expert frame's goal error along Base's OOD rollouts on the oracle seeds, with the
        policy's own retrieval and every ``oracle_retrievals`` one (bench/studies/retrieval.py)."""
        from lerobot.configs.policies import PreTrainedConfig

        from lerobot_fbwm.bench.studies.retrieval import retrieval_goal_errors

        own = PreTrainedConfig.from_pretrained(checkpoint).expert_retrieval
        retrievals = list(dict.fromkeys([own, *self.preset.oracle_retrievals]))
        return retrieval_goal_errors(
            Path(checkpoint),
            self.bench.envs["ood"],
            demos,
            self.bench.oracle_seeds,
            self.preset.eval_batch_size,
            retrievals,
        )

    # ------------------------------------------------------------------ results
    def assemble(
        self, results: Mapping[str, Any], variants: Mapping[str, Any]
    ) -> tuple[dict[str, dict], dict[str, Any] | None, dict[str, Any] | None]:
        """Per split, every row the run's stages measured (``<row>@<variant>`` for the world-model
        ``variants``, ``<row>@<retrieval>`` for the extra retrievals, the Monte-Carlo rows); the
        Monte-Carlo set-up and the retrieval goal errors (None where the run has none)."""
        p = self.preset
        oracle = {
            setting: {**results[f"oracle_{setting}"], "rows": dict(results[f"oracle_{setting}"]["rows"])}
            for setting in ("id", "ood")
        }
        for suffix in (*variants, *p.oracle_retrievals):
            for setting in ("id", "ood"):
                found = results[f"oracle_{suffix}_{setting}"]["rows"]
                oracle[setting]["rows"].update({f"{name}@{suffix}": row for name, row in found.items()})
        mc_setup = None
        if p.mc_oracle:
            for setting in ("id", "ood"):
                found = results[f"oracle_mc_{setting}"]
                oracle[setting]["rows"].update(found["rows"])
                oracle[setting]["mc_self_check"] = found["self_check"]
            mc_setup = {
                "checkpoint": results[self.mc_checkpoint_stage()],
                "episodes": len(self.bench.mc_seeds),
                "draws": p.mc_draws,
                "horizon_chunks": p.mc_horizon_chunks,
                "self_check": {s: oracle[s]["mc_self_check"] for s in ("id", "ood")},
            }
        retrieval = results["retrieval_goal_error"] if p.oracle_retrievals else None
        return oracle, mc_setup, retrieval
