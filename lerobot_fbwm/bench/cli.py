"""``lerobot-fbwm-bench``: reproduce the paper's evidence in simulation from one command.

    lerobot-fbwm-bench --preset=quick --task=r1lite_pick_place --output_dir=outputs/bench_quick

Stages: collect in-distribution expert demos -> train fbwm (diffusion policy + world model) ->
[rollout-data baselines] -> tune guidance on validation seeds -> evaluate every method ID and OOD
(sigma = 0.1 rad) on the same seeded test starts -> results.json, report.md and plots. Finished
stages are skipped when the command is re-run with the same --output_dir.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path

from lerobot_fbwm.bench.presets import PRESETS, TASKS

OVERRIDABLE = (
    "num_demos",
    "train_steps",
    "batch_size",
    "eval_episodes",
    "validation_episodes",
    "eval_batch_size",
    "rollout_checkpoints",
    "rollout_episodes",
    "retrain_steps",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-fbwm-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    parser.add_argument("--task", choices=sorted(TASKS), default="r1lite_pick_place")
    parser.add_argument("--output_dir", type=Path, required=True)
    parser.add_argument("--config", type=Path, help="JSON file with preset overrides (CLI flags win)")
    for name in OVERRIDABLE:
        parser.add_argument(f"--{name}", type=int)
    parser.add_argument("--rollout_baselines", choices=("true", "false"))
    for name in ("guidance_strengths", "feedback_gains", "betas"):
        parser.add_argument(f"--{name}", type=float, nargs="+")
    parser.add_argument(
        "--guidance_form", choices=("score", "step"), help="strength form of the guided methods"
    )
    parser.add_argument("--guidance_steps", type=int, nargs="+")
    parser.add_argument(
        "--analysis",
        type=Path,
        help="Markdown file with the analysis of missed targets; stored in results.json and quoted in the report",
    )
    return parser


def run_bench(argv: list[str] | None = None) -> dict:
    """Parse ``argv``, run the benchmark, write results.json + report; returns the results."""
    args = build_parser().parse_args(argv)
    overrides = json.loads(args.config.read_text()) if args.config else {}
    for name in (
        *OVERRIDABLE,
        "guidance_strengths",
        "guidance_form",
        "feedback_gains",
        "betas",
        "guidance_steps",
    ):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.rollout_baselines is not None:
        overrides["rollout_baselines"] = args.rollout_baselines == "true"
    preset = PRESETS[args.preset].with_overrides(**overrides)
    command = shlex.join(["lerobot-fbwm-bench", *(sys.argv[1:] if argv is None else argv)])

    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    from lerobot_fbwm.bench.pipeline import Benchmark
    from lerobot_fbwm.bench.report import format_table, write_report

    analysis = args.analysis.read_text().strip() if args.analysis else None
    results = Benchmark(args.task, args.preset, preset, args.output_dir, command).run()
    if analysis:
        results["analysis"] = analysis
    (args.output_dir / "results.json").write_text(json.dumps(results, indent=2))
    written = write_report(results, args.output_dir)
    print(format_table(results))
    print(
        f"wrote {args.output_dir / 'results.json'} and {', '.join(sorted(str(p) for p in written.values()))}"
    )
    return results


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    run_bench()


if __name__ == "__main__":
    main()
