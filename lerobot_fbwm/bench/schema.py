"""The shape of a benchmark run's ``results.json``, declared once, and its converter.

``bench/pipeline.py``'s ``Benchmark.assemble`` writes a :class:`BenchResults` with ``schema_version`` =
:data:`SCHEMA_VERSION`; the renderers (``report.py``, ``tables.py``, ``targets.py``, ``value_report.py``,
``examples/results_table.py``) read its fields. A key that a run did not measure is present with the
value ``None`` (a section the report leaves out), never absent: :func:`check_results` refuses a file
that lacks one, or whose version is not this one, and names the command that upgrades it:

    python -m lerobot_fbwm.bench.schema --upgrade docs/results/*/results.json

:func:`upgrade` converts results written before the schema was versioned (version 1: the same keys,
with those added by later stages absent) to the current version: absent keys become ``None``,
measured values are kept as they are, so a re-rendered report shows the same tables.

A run over several training seeds (``--train_seeds``) writes one such file per seed, in
``seed_<k>/results.json``, and at its top an :class:`AggregateResults` (``bench/aggregate.py``): a file
of its own kind (``kind`` = :data:`AGGREGATE_KIND`, ``aggregate_schema_version``), which
:func:`check_results` refuses with a pointer to :func:`check_aggregate`.
"""

# No `from __future__ import annotations`: TypedDict reads NotRequired from evaluated annotations only.
import argparse
import json
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NotRequired, TypedDict

# Version 1: the unversioned results.json of the runs before it; 2: every key present, schema_version.
SCHEMA_VERSION = 2
UPGRADE_COMMAND = "python -m lerobot_fbwm.bench.schema --upgrade"


class SuccessSummary(TypedDict):
    """``stats.success_summary``: successes of a split's test episodes, with the exact 95 % interval."""

    successes: int
    episodes: int
    rate: float
    ci95: list[float]
    outcomes: list[int]


class PairedSummary(SuccessSummary):
    """A row's success paired with Base on the same starts (exact McNemar)."""

    mcnemar_p_vs_base: float | None
    won_vs_base: int
    lost_vs_base: int


class MethodEntry(TypedDict):
    label: str
    id: NotRequired[SuccessSummary]  # a split the run did not evaluate is absent
    ood: NotRequired[SuccessSummary]


class LatentMse(TypedDict):
    """``pipeline.mean_mse`` of one split: open-loop and feedback latent MSE along the test rollouts."""

    open_loop: float | None
    feedback: float | None
    reduction: float | None
    steps: int
    chunks_per_episode: list[int]
    episodes: int
    white_residual_reduction: NotRequired[float]  # rollout MSE with a numeric gain only


class CalibratedOneStep(TypedDict):
    """``pipeline.calibrated_one_step``: the calibrated gain's one-step error along Base's rollouts."""

    open_loop: float
    feedback: float
    reduction: float | None
    steps: int
    dims_fed_back: int
    dims: int
    gain_source: str | None
    episodes: int


class Residual(TypedDict):
    """Base's OOD residual norms along its first test episode and the bound of the paper's Theorem."""

    norms: list[float]
    gamma: float
    gain: Any  # the observer's L: a number, one per dimension, or "calibrated"
    bound: Any


class OwnRolloutSplit(TypedDict):
    one_step_mse: float | None
    visited_distance: float | None
    phases: dict[str, int] | None


class OwnRollouts(TypedDict):
    label: str
    id: NotRequired[OwnRolloutSplit]
    ood: NotRequired[OwnRolloutSplit]


class MethodDiagnostics(TypedDict):
    """One guided method's diagnostics: per split the first-chunk probe and the sampler's means."""

    label: str
    residual_autocorrelation: dict[str, Any] | None
    id: NotRequired[dict[str, Any]]
    ood: NotRequired[dict[str, Any]]


class Diagnostics(TypedDict):
    probe: str
    test_episodes: int
    methods: dict[str, MethodDiagnostics]


class MethodTuning(TypedDict):
    """``Benchmark.tune_method``: the coordinate search of one method on the OOD validation seeds."""

    grid: list[dict[str, Any]]
    chosen: dict[str, Any]
    validation_success: float
    strength_zero_success: float | None
    no_gain: bool | None
    validation_episodes: int


class Tuning(TypedDict):
    methods: dict[str, MethodTuning]


class OracleRowEntry(TypedDict):
    """A decomposition row (``oracle.ORACLE_ROWS``, ``MC_ROWS``, ``<row>@<variant>``): its success per
    split paired with Base, and its ranking diagnostics (``ranking_diagnostics`` for the energy rows,
    ``mc_diagnostics`` for the Monte-Carlo rows ``rank_mc_oracle`` / ``rank_mc_oracle_wide``)."""

    label: str
    oracle: bool  # ranked with the simulator (an oracle, not deployable)
    id: NotRequired[PairedSummary]
    ood: NotRequired[PairedSummary]
    diagnostics: NotRequired[dict[str, Any]]  # OOD
    diagnostics_id: NotRequired[dict[str, Any]]


class MonteCarloSetup(TypedDict):
    """How the Monte-Carlo rows ran: on which checkpoint, episodes, draws per candidate, horizon, and the
    lookahead's self-check per split."""

    checkpoint: str
    episodes: int
    draws: int
    horizon_chunks: int
    self_check: dict[str, dict[str, Any]]


class OracleConfig(TypedDict):
    candidates: int
    candidate_noise: float
    episodes: int
    settings_from: str
    base: dict[str, SuccessSummary]
    state_copy_max_deviation: float
    mc: MonteCarloSetup | None


class OnlineVariant(TypedDict):
    """``online_world_model.run_online_rounds``: per round its rollouts and the world model's error."""

    rounds: list[dict[str, Any]]
    checkpoint: str
    guidance: dict[str, Any] | None


class EnsembleVariant(TypedDict):
    checkpoint: str
    members: int
    steps: int
    disagreement_penalty: float
    disagreement_gate: Any
    calibration: dict[str, Any]


class WorldModelVariants(TypedDict):
    online: NotRequired[OnlineVariant]
    ensemble: NotRequired[EnsembleVariant]


class ValueHeldOut(TypedDict):
    """``value_rows.value_calibration``: the value on the unguided policy's held-out test rollouts."""

    episodes: int
    successes: list[bool]
    calibration: dict[str, Any]
    start_value_calibration: dict[str, Any]
    auroc_failure_start_value: float | None
    goal_mismatch: dict[str, Any] | None


class ValueVariantEntry(TypedDict):
    label: str
    starts: list[str]
    checkpoint: str
    rollout_episodes: int
    rollout_successes: int
    held_out: dict[str, ValueHeldOut]


class ValueRow(TypedDict):
    """A value row (``rank_value``, ``rank_value_wide``, ``ours_value``, the baselines; ``@<variant>``)."""

    label: str
    guidance: dict[str, Any]
    id: PairedSummary
    ood: PairedSummary
    diagnostics_id: NotRequired[dict[str, Any]]
    diagnostics_ood: NotRequired[dict[str, Any]]
    tuning: NotRequired[MethodTuning]  # ours_value only


class ValueConfig(TypedDict):
    episodes_per_split: int
    seeds: dict[str, list[int]]
    steps: int
    target: str


class ValueResults(TypedDict):
    """``value_rows.ValueStages.assemble``: the learned value's rollouts, variants and rows."""

    config: ValueConfig
    rollouts: dict[str, dict[str, Any]]
    variants: dict[str, ValueVariantEntry]
    rows: dict[str, ValueRow]
    # The perfect-model value rows on the oracle seeds (value_rows.VALUE_ORACLE_ROW); runs before it
    # have none.
    oracle_rows: NotRequired[dict[str, ValueRow]]


class Regime(TypedDict):
    observations: str
    num_demos: int
    demo_style: str
    # The envs' scene and the OOD split's sigma; runs before they were options have neither (wide, 0.1).
    scene: NotRequired[str]
    ood_joint_noise_std: NotRequired[float]


class RunConfig(TypedDict):
    preset: dict[str, Any]
    env: dict[str, dict[str, Any]]
    demos: dict[str, Any]


class Seeds(TypedDict):
    validation: list[int]
    test: list[int]


class BenchResults(TypedDict):
    """``results.json``. ``None``: the run did not measure that part (its report section is left out)."""

    schema_version: int
    task: str
    preset: str
    regime: Regime | None
    command: str
    versions: dict[str, str]
    config: RunConfig
    seeds: Seeds
    calibration: dict[str, Any] | None
    tuning: Tuning
    methods: dict[str, MethodEntry]
    latent_mse: dict[str, LatentMse]
    latent_mse_one_step: dict[str, LatentMse]
    latent_mse_one_step_calibrated: dict[str, CalibratedOneStep] | None
    controllability: dict[str, list[float]]
    trajectory: dict[str, list]
    residual: Residual | dict[str, Any]  # empty without a trajectory
    diagnostics: Diagnostics
    own_rollouts: dict[str, OwnRollouts]
    oracle: dict[str, OracleRowEntry] | None
    oracle_config: OracleConfig | None
    wm_variants: WorldModelVariants | None
    value: ValueResults | None
    stage_seconds: dict[str, float]
    analysis: str | None  # the run's analysis of missed targets (``--analysis``), quoted in the report
    # The retrieved expert frame's goal error per expert retrieval (bench/studies/retrieval.py), with
    # ``--oracle_retrievals``; runs before it was measured have no key.
    retrieval: NotRequired[dict[str, Any] | None]


# ---------------------------------------------------------------------------------------------------
# The aggregate of several training seeds (``bench/aggregate.py``): ``<output_dir>/results.json`` of a
# ``--train_seeds`` run, beside its ``seed_<k>/results.json``.
AGGREGATE_KIND = "fbwm-bench-aggregate"
AGGREGATE_SCHEMA_VERSION = 1


class SeedRate(TypedDict):
    """One seed's success on a split, and its own paired test against that seed's Base (None for Base)."""

    successes: int
    episodes: int
    rate: float
    won_vs_base: int | None
    lost_vs_base: int | None
    mcnemar_p_vs_base: float | None


class PooledRate(TypedDict):
    """Successes over every seed's episodes together, with the 95 % Wilson interval."""

    successes: int
    episodes: int
    rate: float
    ci95: list[float]


class PooledVsBase(TypedDict):
    """Won / lost against Base on the same episodes pooled over the seeds (``stats.pooled_mcnemar``), and
    the minimum detectable effect of this row's own pairs and discordance."""

    won: int
    lost: int
    pairs: int
    p_value: float
    base_rate: float  # pooled Base on the same pairs
    difference: float  # pooled rate - base_rate
    discordance_rate: float
    mde: float | None


class SplitAggregate(TypedDict):
    """A row on one split over the seeds that ran it."""

    seeds: list[int]
    per_seed_rates: list[float]  # in the order of ``seeds``
    per_seed: dict[str, SeedRate]  # by seed, as a string
    pooled: PooledRate
    mean: float
    sd: float | None  # sample sd across seeds; None with one seed
    vs_base: PooledVsBase | None  # None for Base itself
    not_repeated: list[str]  # why a per-seed result does not repeat (empty: it does, or no test)


class AggregateRow(TypedDict):
    label: str
    oracle: bool  # ranked with the simulator (an oracle row, not deployable)
    id: NotRequired[SplitAggregate]
    ood: NotRequired[SplitAggregate]


class MinimumDetectableEffect(TypedDict):
    """The smallest Ours - Base difference the design detects (``stats.minimum_detectable_effect``)."""

    comparison: str
    split: str
    pairs: int
    discordant: int
    discordance_rate: float
    alpha: float
    power: float
    mde: float | None
    power_at_mde: float | None
    convention: str | None  # how a discordance of 0 (all ties) is read


class NotRepeated(TypedDict):
    group: str  # methods, oracle or value
    row: str
    label: str
    split: str
    reason: str


class AggregateResults(TypedDict):
    """``<output_dir>/results.json`` of a ``--train_seeds`` run."""

    kind: str
    aggregate_schema_version: int
    task: str
    preset: str
    command: str
    train_seeds: list[int]
    seed_dirs: dict[str, str]  # seed -> its directory, relative to the aggregate's
    seed_seconds: dict[str, float]  # seed -> the sum of its stages' seconds
    test_seeds: list[int]
    alpha: float
    power: float
    stratified_test: str
    methods: dict[str, AggregateRow]
    oracle: dict[str, AggregateRow]
    value: dict[str, AggregateRow]
    mde: MinimumDetectableEffect | None  # Ours - Base OOD; None without both rows
    not_repeated: list[NotRepeated]
    headline: str
    # The pooled rows where chosen (``--rows``; None: every row), and the preset fields whose values
    # differ between the seeds' runs (field -> seed -> value). Absent from aggregates written before them.
    rows: NotRequired[list[str] | None]
    design_differences: NotRequired[dict[str, dict[str, Any]]]


def is_aggregate(results: Mapping[str, Any]) -> bool:
    return results.get("kind") == AGGREGATE_KIND


def check_aggregate(results: Mapping[str, Any], source: str = "results.json") -> AggregateResults:
    """``results`` as :class:`AggregateResults`; :class:`SchemaError` for another kind, another version
    or a missing key."""
    if not is_aggregate(results):
        raise SchemaError(f"{source} is not a training-seed aggregate (kind {results.get('kind')!r}).")
    version = results.get("aggregate_schema_version")
    if version != AGGREGATE_SCHEMA_VERSION:
        raise SchemaError(
            f"{source} has aggregate schema version {version}; this bench reads version "
            f"{AGGREGATE_SCHEMA_VERSION}. Rebuild it from its seed directories with "
            f"`python -m lerobot_fbwm.bench.aggregate {Path(source).parent}`."
        )
    missing = missing_keys(results, AggregateResults)
    if missing:
        raise SchemaError(f"{source} lacks {', '.join(missing)}.")
    return typing.cast(AggregateResults, results)


class EvaluationStage(TypedDict):
    """A cached ``eval_<method>_<split>`` stage: ``Benchmark.evaluate_method``."""

    summary: SuccessSummary
    latent_mse: dict[str, Any]
    latent_mse_one_step: dict[str, Any]
    latent_mse_one_step_calibrated: dict[str, Any] | None
    trajectory: dict[str, list] | None
    controllability: list[float]
    guidance: dict[str, Any]
    feedback_dt: float
    diagnostics: dict[str, Any] | None
    phases: dict[str, int] | None
    visited_distance: float | None


class DemosStage(TypedDict):
    """The cached ``collect_demos`` stage: ``Benchmark.collect_demos``."""

    repo_id: str
    root: str
    kept: int
    attempted: int
    expert_success_rate: float
    demo_style: str
    variety: dict[str, Any]


def stage_shape(name: str) -> type | None:
    """The declared result of a cached stage, for the stages whose results the renderers read."""
    if name.startswith("eval_"):
        return EvaluationStage
    return DemosStage if name == "collect_demos" else None


class SchemaError(ValueError):
    """Results (or a cached stage) in a shape this version of the bench does not read."""


def _typed_dict(annotation: Any) -> type | None:
    """The TypedDict inside ``annotation`` (``X``, ``X | None``), if any."""
    if typing.is_typeddict(annotation):
        return annotation
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        found = [a for a in typing.get_args(annotation) if typing.is_typeddict(a)]
        return found[0] if len(found) == 1 else None
    return None


def missing_keys(value: Any, shape: type, path: str = "") -> list[str]:
    """Every required key of ``shape`` (a TypedDict) absent from ``value``, recursively, as dotted paths."""
    if not isinstance(value, Mapping):
        return []
    hints = typing.get_type_hints(shape)
    missing = [f"{path}{key}" for key in sorted(shape.__required_keys__) if key not in value]
    for key, annotation in hints.items():
        if key not in value or value[key] is None:
            continue
        nested = _typed_dict(annotation)
        if nested is not None:
            missing += missing_keys(value[key], nested, f"{path}{key}.")
        elif typing.get_origin(annotation) is dict and isinstance(value[key], Mapping):
            item = _typed_dict(typing.get_args(annotation)[1])
            if item is not None:
                for name, entry in value[key].items():
                    missing += missing_keys(entry, item, f"{path}{key}.{name}.")
    return missing


def require_version(results: Mapping[str, Any], source: str = "results.json") -> BenchResults:
    """``results`` as :class:`BenchResults` if it is of the current version; else :class:`SchemaError`,
    naming the upgrade command (the renderers read the current fields only)."""
    if is_aggregate(results):
        raise SchemaError(
            f"{source} is the aggregate of several training seeds ({AGGREGATE_KIND}), not one run's results: "
            "check it with schema.check_aggregate; each seed's own results are in seed_<k>/results.json."
        )
    version = results.get("schema_version", 1)
    if version != SCHEMA_VERSION:
        raise SchemaError(
            f"{source} has results schema version {version}; this bench reads version {SCHEMA_VERSION}. "
            f"Convert it with `{UPGRADE_COMMAND} {source}`."
        )
    return typing.cast(BenchResults, results)


def check_results(results: Mapping[str, Any], source: str = "results.json") -> BenchResults:
    """``results`` as :class:`BenchResults`; raises :class:`SchemaError`, naming the upgrade command,
    for another version or a missing key."""
    require_version(results, source)
    missing = missing_keys(results, BenchResults)
    if missing:
        raise SchemaError(
            f"{source} lacks {', '.join(missing)} (schema version {SCHEMA_VERSION} writes every key, "
            "None where a run did not measure it)."
        )
    return typing.cast(BenchResults, results)


def check_stage(name: str, record: Mapping[str, Any], path: Path) -> None:
    """Refuse a cached stage record that this version of the bench cannot read, saying how to re-run it.

    A record without ``schema_version`` (version 1) has the same shape as a current one when its result
    holds every key of the stage's declared shape; one from a stage that an older bench wrote without
    some of them is refused, as is any record of a newer version.
    """
    version = record.get("schema_version", 1)
    rerun = f"delete {path} and run the same lerobot-fbwm-bench command again: it recomputes that stage"
    if version > SCHEMA_VERSION:
        raise SchemaError(f"Stage {name} was cached by a newer bench (schema version {version}): {rerun}.")
    shape = stage_shape(name)
    missing = missing_keys(record["result"], shape) if shape is not None else []
    if missing:
        raise SchemaError(
            f"Stage {name} was cached by an older version of the bench (its result lacks "
            f"{', '.join(missing)}): {rerun}."
        )


def write_json_atomically(path: Path, value: Any) -> None:
    """``value`` as JSON at ``path``, through a temporary file: a run killed mid-write leaves no half file
    that a resumed run would read as finished."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(value))
    partial.replace(path)


def load_results(path: Path | str) -> BenchResults:
    """Read and check a ``results.json``."""
    return check_results(json.loads(Path(path).read_text()), str(path))


def _fill(value: dict[str, Any], keys: tuple[str, ...]) -> None:
    for key in keys:
        value.setdefault(key, None)


def upgrade(results: Mapping[str, Any]) -> BenchResults:
    """Version-1 results (no ``schema_version``) converted to the current schema; current ones unchanged.

    Parts that the run did not measure become ``None``: what version 1 expressed by leaving the key out
    (a stage added by a later version of the bench, a part the run skipped). Nothing measured changes.
    """
    upgraded = json.loads(json.dumps(results))  # a deep copy
    version = upgraded.get("schema_version", 1)
    if version == SCHEMA_VERSION:
        return check_results(upgraded)
    if version != 1:
        raise SchemaError(f"No conversion from results schema version {version} to {SCHEMA_VERSION}.")
    _fill(
        upgraded,
        (
            "regime",
            "calibration",
            "latent_mse_one_step_calibrated",
            "oracle",
            "oracle_config",
            "wm_variants",
            "value",
            "analysis",
        ),
    )
    if upgraded["oracle_config"] is not None:
        upgraded["oracle_config"].setdefault("mc", None)
    for entry in upgraded.get("own_rollouts", {}).values():
        for setting in ("id", "ood"):
            if setting in entry:
                _fill(entry[setting], ("one_step_mse", "visited_distance", "phases"))
    for entry in upgraded.get("diagnostics", {}).get("methods", {}).values():
        entry.setdefault("residual_autocorrelation", None)
    for tuned in upgraded.get("tuning", {}).get("methods", {}).values():
        _fill(tuned, ("strength_zero_success", "no_gain"))
    upgraded["schema_version"] = SCHEMA_VERSION
    return check_results(upgraded)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", type=Path, help="results.json files")
    parser.add_argument(
        "--upgrade", action="store_true", help="rewrite each file in the current schema (else: check it)"
    )
    args = parser.parse_args(argv)
    failed = False
    for path in args.paths:
        results = json.loads(path.read_text())
        try:
            if is_aggregate(results):  # rebuilt from its seeds' files, never upgraded in place
                check_aggregate(results, str(path))
                print(f"{path}: training-seed aggregate, version {AGGREGATE_SCHEMA_VERSION}")
            elif args.upgrade:
                before = results.get("schema_version", 1)
                path.write_text(json.dumps(upgrade(results), indent=2) + "\n")
                print(f"{path}: schema version {before} -> {SCHEMA_VERSION}")
            else:
                check_results(results, str(path))
                print(f"{path}: schema version {SCHEMA_VERSION}")
        except SchemaError as error:
            print(f"{path}: {error}", file=sys.stderr)
            failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
