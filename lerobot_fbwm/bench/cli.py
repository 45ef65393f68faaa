"""``lerobot-fbwm-bench``: reproduce the paper's evidence in simulation from one command.

    lerobot-fbwm-bench --preset=quick --task=r1lite_pick_place --output_dir=outputs/bench_quick
    lerobot-fbwm-bench --preset=full --task=fetch_pick_place --output_dir=outputs/bench_fetch \\
        --rollout_baselines=false --guidance_strengths='[0,0.1,0.3]' --train_steps=4000

Stages: collect in-distribution expert demos -> train fbwm (diffusion policy + world model) ->
[rollout-data baselines] -> tune guidance on validation seeds -> evaluate every method ID and OOD
(sigma = 0.1 rad) on the same seeded test starts -> the decomposition (oracle) rows -> results.json,
report.md and plots. Re-run with the same --output_dir, a finished stage is read back when its inputs
(the preset fields it reads, the env config, the records it reads) are unchanged; one whose inputs
changed re-runs, with every stage downstream of it, and its log line says which inputs
(``bench/stages.py``). ``--train_seeds='[0,1,2]'`` runs all of it once per training seed in
``<output_dir>/seed_<k>/`` (``lerobot-train --seed=k``; the same demos, validation and test seeds) and
writes the aggregate over the seeds (``bench/aggregate.py``) at ``<output_dir>``; each seed resumes on
its own. Every preset value (``BenchPreset``) can be overridden by its flag (lists as ``'[a,b]'``), or
from a JSON file (``--config``); flags win over the file.
"""

# No `from __future__ import annotations`: draccus reads real annotation types.
import dataclasses
import json
import logging
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import draccus
from lerobot.configs import parser

from lerobot_fbwm.bench.presets import PRESETS, BenchPreset, task_spec
from lerobot_fbwm.extras import require_extra


@dataclass
class PresetOverrides:
    """One optional flag per ``BenchPreset`` field; None keeps the preset's value."""

    num_demos: int | None = None
    train_steps: int | None = None
    batch_size: int | None = None
    # Test episodes per method and setting (ID, OOD).
    eval_episodes: int | None = None
    # OOD validation episodes per tuning grid point.
    validation_episodes: int | None = None
    eval_batch_size: int | None = None
    # Tuning grid: strengths (lambda for guidance_form=score, eta for step; 0 = unguided), tau_g, L, beta.
    guidance_strengths: list[float] | None = None
    guided_denoising_steps: list[int] | None = None
    feedback_gains: list[float] | None = None
    betas: list[float] | None = None
    # Run the rollout-data baselines (Mixed BC, Filtered BC, Rollout guidance).
    rollout_baselines: bool | None = None
    rollout_checkpoints: int | None = None
    rollout_episodes: int | None = None
    # Extra training steps of each rollout-data baseline (the preset's None: train_steps).
    retrain_steps: int | None = None
    # lerobot-train --policy.* flags of every training run.
    policy_flags: list[str] | None = None
    # Strength form of the guided methods: score or step.
    guidance_form: str | None = None
    # Unguided ID episodes of the base policy that refit its OOD gate and calibrated feedback gain.
    calibration_episodes: int | None = None
    # Decomposition rows (bench/studies/oracle.py): N candidates, the noise sigma of the widened set (normalised
    # action units), and how many of the test seeds of each split they run on (the preset's None: all).
    oracle_candidates: int | None = None
    oracle_candidate_noise: float | None = None
    oracle_episodes: int | None = None
    # Perturbed-execution episodes that train the world model only, and their action noise (normalised).
    wm_data_episodes: int | None = None
    wm_data_noise: float | None = None
    # World-model variant rows: online world-modelling rounds (guided rollouts + frozen-policy fine-tune),
    # their episodes and steps per round; a K-member ensemble (0: none), its steps, penalty and gate.
    online_rounds: int | None = None
    online_episodes: int | None = None
    online_steps: int | None = None
    ensemble_members: int | None = None
    ensemble_steps: int | None = None
    ensemble_penalty: float | None = None
    ensemble_gate: float | None = None
    # Monte-Carlo lookahead oracle rows: on or off, which (rank_mc_oracle: own samples,
    # rank_mc_oracle_wide: noisy copies), their test seeds per split (the preset's None: the oracle's),
    # noise draws per candidate, continuation horizon in chunks (None: to the episode's end).
    mc_oracle: bool | None = None
    mc_rows: list[str] | None = None
    mc_episodes: int | None = None
    mc_draws: int | None = None
    mc_horizon_chunks: int | None = None
    # Learned success value: rollouts per split of starts (0: no value stages), value-only training
    # steps, and the rollout baselines retrained on the value's rollouts.
    value_episodes: int | None = None
    value_steps: int | None = None
    value_baselines: bool | None = None
    value_variants: list[str] | None = None
    # Expert demo style (scripted or varied), camera size of image tasks, and their extra policy flags.
    demo_style: str | None = None
    image_size: int | None = None
    image_policy_flags: list[str] | None = None
    # lerobot-train --seed of every training run of a single run (default: lerobot-train's, 1000).
    train_seed: int | None = None
    # Scene of every env (wide: the task's own sampling, narrow: one goal and objects within +-3 cm, fixed:
    # one scene) and the OOD split's initial-joint sigma in rad (the preset's: wide, 0.1).
    scene: str | None = None
    ood_joint_noise_std: float | None = None
    # Steps per policy episode (None: the task's own cap; the expert demos always keep it): smoke runs.
    episode_length: int | None = None
    # Expert retrievals besides the policy's own whose decomposition rows the run adds, e.g. '[context]'.
    oracle_retrievals: list[str] | None = None

    def overrides(self) -> dict[str, Any]:
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(PresetOverrides)
            if getattr(self, f.name) is not None
        }


@dataclass
class BenchConfig(PresetOverrides):
    # Where stages, data, checkpoints, results.json, report.md and the plots go (required).
    output_dir: Path | None = None
    # Preset: quick, full or regime (40 varied demos, every method row, CPU-sized images).
    preset: str = "quick"
    # Task: r1lite_pick_place, r1lite_two_stage, fetch_pick_place, r1lite_pick_place_images,
    # fetch_pick_place_images, or metaworld:<task> for any MetaWorld v3 task (metaworld:pick-place-v3).
    task: str = "r1lite_pick_place"
    # JSON file with preset overrides (the flags above win).
    config: Path | None = None
    # Markdown file with the analysis of missed targets; stored in results.json and quoted in the report.
    analysis: Path | None = None
    # Progress bars (demo collection, rollout recording, tuning grid).
    progress: bool = True
    # Training seeds, e.g. '[0,1,2]': one complete run per seed in <output_dir>/seed_<k>/ (lerobot-train
    # --seed=k, the same demos and test seeds), then the aggregate over the seeds (results.json, report.md)
    # at <output_dir>. Default: one run at <output_dir> with lerobot-train's default seed.
    train_seeds: list[int] | None = None

    def __post_init__(self) -> None:
        if self.output_dir is None:
            raise ValueError("lerobot-fbwm-bench needs --output_dir=<directory>.")
        if self.preset not in PRESETS:
            raise ValueError(f"Unknown --preset={self.preset!r}; choose one of {sorted(PRESETS)}.")
        try:
            task_spec(self.task)
        except ValueError as exc:
            raise ValueError(f"Unknown --task={self.task!r}: {exc}") from exc
        self.output_dir = Path(self.output_dir)
        if self.train_seeds is not None:
            seeds = list(self.train_seeds)
            if not seeds or len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds):
                raise ValueError(f"--train_seeds needs distinct seeds >= 0, got {seeds}.")
            if self.train_seed is not None:
                raise ValueError("Give --train_seed (one run) or --train_seeds (one run per seed), not both.")
            self.train_seeds = seeds

    def resolved_preset(self) -> BenchPreset:
        """The preset with the ``--config`` file's overrides, then the flags'."""
        from_file = json.loads(Path(self.config).read_text()) if self.config else {}
        unknown = sorted(set(from_file) - {f.name for f in dataclasses.fields(BenchPreset)})
        if unknown:
            raise ValueError(f"{self.config}: unknown preset fields {unknown}.")
        preset = PRESETS[self.preset].with_overrides(**{**from_file, **self.overrides()})
        from lerobot_fbwm.bench.studies.rows import VALUE_VARIANTS

        unknown = sorted(set(preset.value_variants) - set(VALUE_VARIANTS))
        if unknown or not preset.value_variants:
            raise ValueError(
                f"--value_variants needs one or more of {list(VALUE_VARIANTS)}, got {preset.value_variants}."
            )
        return preset


def run_benchmark(cfg: BenchConfig, command: str) -> dict:
    """Run the benchmark of ``cfg``, write results.json + report; returns the results (with
    ``--train_seeds``: every seed's run in ``seed_<k>/``, then the aggregate, which it returns)."""
    require_extra("bench", "lerobot-fbwm-bench")
    preset = cfg.resolved_preset()

    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    output_dir = Path(cfg.output_dir)
    if cfg.train_seeds is None:
        return _run_one(cfg, preset, output_dir, command)
    if preset.train_seed is not None:
        raise ValueError(f"{cfg.config} sets train_seed; --train_seeds sets it per seed, so leave it out.")
    from lerobot_fbwm.bench.aggregate import seed_dir, write_aggregate

    for seed in cfg.train_seeds:
        # A finished seed re-runs from its cached stages only (each "done earlier, skipped").
        _run_one(cfg, preset.with_overrides(train_seed=seed), seed_dir(output_dir, seed), command)
    aggregate = write_aggregate(output_dir, cfg.train_seeds, command)
    print(aggregate["headline"])
    print(f"wrote {output_dir / 'results.json'} and {output_dir / 'report.md'} (the aggregate)")
    return aggregate


def _run_one(cfg: BenchConfig, preset: BenchPreset, output_dir: Path, command: str) -> dict:
    """One complete run of the benchmark in ``output_dir``: results.json, report and plots."""
    from lerobot_fbwm.bench.pipeline import Benchmark
    from lerobot_fbwm.bench.report import format_table, write_report

    analysis = Path(cfg.analysis).read_text().strip() if cfg.analysis else None
    results = Benchmark(cfg.task, cfg.preset, preset, output_dir, command, progress=cfg.progress).run()
    if analysis:
        results["analysis"] = analysis
    (output_dir / "results.json").write_text(json.dumps(results, indent=2))
    written = write_report(results, output_dir)
    print(format_table(results))
    print(f"wrote {output_dir / 'results.json'} and {', '.join(sorted(str(p) for p in written.values()))}")
    return results


def parse_config(argv: list[str] | None = None) -> BenchConfig:
    """``argv`` (default: the command line) as a ``BenchConfig``."""
    return draccus.parse(BenchConfig, args=sys.argv[1:] if argv is None else list(argv))


def run_bench(argv: list[str] | None = None) -> dict:
    """Parse ``argv`` (default: the command line), run the benchmark; returns the results."""
    args = sys.argv[1:] if argv is None else list(argv)
    return run_benchmark(parse_config(args), shlex.join(["lerobot-fbwm-bench", *args]))


@parser.wrap()
def bench(cfg: BenchConfig) -> dict:
    """The console script: LeRobot's draccus wrapper (``--help``, ``--config_path``) over ``sys.argv``."""
    return run_benchmark(cfg, shlex.join(["lerobot-fbwm-bench", *sys.argv[1:]]))


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    bench()


if __name__ == "__main__":
    main()
