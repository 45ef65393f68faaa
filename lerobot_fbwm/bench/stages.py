"""The bench's stage cache: stages declared once, each record keyed by a hash of the inputs it read.

A :class:`Stage` names its function, the preset fields it reads (``fields``) and the stages whose results
it reads (``after``); ``bench/pipeline.py`` declares the whole run as one list of them, in order, and
:class:`StageRunner` runs it: the plan and the progress total are that list's enabled stages.

Every stage writes ``stages/<name>.json`` when it finishes, with its ``inputs``: the run's context (the
env configs and the seed ranges, ``Benchmark.context``), the values of its preset fields and a digest of
each upstream record (that record's own inputs hash, its result and the id of the run that computed
it), and ``inputs_hash``, their sha256. A re-run reads a record back only when its inputs are the ones
it would read now; otherwise it recomputes the stage and says which inputs changed, and since the
recomputed record has a new digest, everything downstream follows. Deleting a record recomputes that
stage (and so what reads it). A record written before inputs were recorded (no ``inputs_hash``) is kept,
with a printed warning, and stamped with the current inputs: the stage folders of runs started before
this cache resume as they did, and from then on their inputs are checked.

While it runs, a stage's function sees only what it declared: its upstream results, and the preset
through :class:`PresetView`, which refuses an undeclared field, so a field a stage reads cannot be left
out of its hash.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lerobot_fbwm.bench.schema import SCHEMA_VERSION, check_stage, write_json_atomically

# A stage's function: its upstream results by stage name (only those it declared) -> its result (JSON).
StageFunction = Callable[[Mapping[str, Any]], Any]
# The file in a stage's scratch folder that names the inputs its kept partial work was computed from.
SCRATCH_HASH_FILE = "inputs_hash.txt"
CONTEXT_KEY = "context"

# The base checkpoint's stages: trained, then calibrated in place (its OOD gate and feedback gain), the
# first one's result its path. A stage that loads the base checkpoint reads both.
BASE_STAGES = ("train_fbwm", "calibrate_own_rollouts")
# The preset fields of the bench's kinds of stage (``Stage.fields``). A training run: its flags
# (``training_runs.train_args``) and the seed of the enclosing ``training_seed`` block.
TRAIN_FIELDS = ("train_steps", "batch_size", "policy_flags", "rollout_checkpoints", "train_seed")
RETRAIN_FIELDS = (*TRAIN_FIELDS, "retrain_steps")
# An evaluation on the test seeds, and the coordinate search on the validation seeds.
EVAL_FIELDS = ("eval_episodes", "eval_batch_size")
TUNE_FIELDS = (
    "guidance_strengths",
    "guided_denoising_steps",
    "feedback_gains",
    "betas",
    "guidance_form",
    "validation_episodes",
    "eval_batch_size",
)
# The studies' stages declare their own (bench/studies/: oracle_stages, world_model_variants, value_rows).


class StudyStages:
    """A study's group of stages in one ``Benchmark`` run (bench/studies/): its stage functions read the
    bench's envs, seeds and ``preset`` (inside a stage: the fields that stage declared)."""

    def __init__(self, bench: Any):
        self.bench = bench

    @property
    def preset(self) -> Any:
        return self.bench.preset


@dataclass(frozen=True)
class Stage:
    """One cached step of the bench: ``fn(upstream results)`` -> a JSON result.

    ``fields``: the preset fields it reads; ``after``: the stages whose results (and side effects on disk,
    such as a checkpoint calibrated in place) it reads; ``enabled``: whether this run has it;
    ``scratch``: a folder it keeps partial work in while it runs (a Monte-Carlo stage's finished rows),
    valid only for the inputs it was written with, and removed once the record is written.
    """

    name: str
    fn: StageFunction
    fields: tuple[str, ...] = ()
    after: tuple[str, ...] = ()
    enabled: bool = True
    scratch: Path | None = None


class PresetView:
    """A preset that lets a stage read its declared ``fields`` only (``AttributeError`` for any other)."""

    def __init__(self, preset: Any, fields: Sequence[str], stage: str):
        object.__setattr__(self, "_preset", preset)
        object.__setattr__(self, "_fields", frozenset(fields))
        object.__setattr__(self, "_stage", stage)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in self._fields:
            return getattr(self._preset, name)
        raise AttributeError(
            f"Stage {self._stage} reads preset field {name!r}, which it does not declare: add it to the "
            "stage's fields (bench/pipeline.py), so that a change of it re-runs the stage."
        )

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"Stage {self._stage} may not set preset field {name!r}.")


def digest(value: Any) -> str:
    """sha256 of ``value``'s canonical JSON (sorted keys; objects JSON lacks as their ``str``)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def record_digest(record: Mapping[str, Any]) -> str:
    """What a downstream stage's inputs hold of an upstream record: its inputs hash, its result and the
    run that computed it, so that a recomputed stage re-runs what reads it even where its result (a
    checkpoint's path) reads the same."""
    return digest([record.get("inputs_hash"), record.get("run_id"), record["result"]])


def changed_inputs(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """The inputs (preset fields, upstream stages, ``context``) that differ between two records'."""
    return sorted(key for key in old.keys() | new.keys() if old.get(key) != new.get(key))


class StageRunner:
    """Runs the declared ``stages`` (the enabled ones, in order) once each into ``<output_dir>/stages``.

    ``context``: what every stage reads besides its fields and upstream records (the env configs, the
    seed ranges; a change of it re-runs every stage, reported as ``context``); ``preset``: the run's
    preset, of which a stage sees its declared fields only: ``reading(view)``, a context manager given the
    stage's ``PresetView``, is entered around its function. A cached stage in another schema is refused
    (``schema.check_stage``).
    """

    def __init__(
        self,
        output_dir: Path,
        stages: Sequence[Stage],
        context: Mapping[str, Any] | None = None,
        preset: Any = None,
        reading: Callable[[PresetView], AbstractContextManager] | None = None,
    ):
        self.dir = output_dir / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log_path = output_dir / "stage_log.txt"
        names = [s.name for s in stages if s.enabled]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"Stages declared twice: {repeated}.")
        self.stages = [s for s in stages if s.enabled]
        for position, stage in enumerate(self.stages):
            missing = [n for n in stage.after if n not in names[:position]]
            if missing:
                raise ValueError(f"Stage {stage.name} reads {missing}, which do not run before it.")
        self.context_digest = digest(context or {})
        self.preset = preset
        self.reading = reading
        self.count = 0
        self.records: dict[str, dict[str, Any]] = {}
        self.durations: dict[str, float] = {}

    @property
    def plan(self) -> list[str]:
        """The names of the stages this run runs, in order."""
        return [s.name for s in self.stages]

    @property
    def total(self) -> int:
        return len(self.stages)

    def run_all(self) -> dict[str, Any]:
        """Every stage in order; their results by name."""
        return {stage.name: self.run(stage) for stage in self.stages}

    def inputs(self, stage: Stage) -> dict[str, Any]:
        """What ``stage`` reads: the context's digest, its preset fields' values and its upstream records'
        digests (``record_digest``)."""
        found: dict[str, Any] = {CONTEXT_KEY: self.context_digest}
        found.update({field: getattr(self.preset, field) for field in stage.fields})
        found.update({f"stage:{name}": record_digest(self.records[name]) for name in stage.after})
        return json.loads(json.dumps(found, default=str))  # as a record holds them: tuples as lists

    def run(self, stage: Stage) -> Any:
        """``stage``'s result: its cached record's where that was computed from the same inputs, else
        ``stage.fn``'s, cached."""
        if self.count >= len(self.stages) or self.stages[self.count] is not stage:
            raise RuntimeError(f"Stage {stage.name!r} runs out of the declared order.")
        self.count += 1
        path = self.dir / f"{stage.name}.json"
        prefix = f"[stage {self.count}/{self.total}] {stage.name}"
        inputs = self.inputs(stage)
        inputs_hash = digest(inputs)
        record = json.loads(path.read_text()) if path.exists() else None
        if record is not None:
            check_stage(stage.name, record, path)
            if "inputs_hash" not in record:
                self._log(
                    f"{prefix}: cached before its inputs were recorded; kept, as if computed from this "
                    f"run's inputs (delete {path} to recompute it)"
                )
                record.update(inputs=inputs, inputs_hash=inputs_hash, run_id=uuid.uuid4().hex)
                write_json_atomically(path, record)
            elif record["inputs_hash"] == inputs_hash:
                self._log(f"{prefix}: done earlier, skipped")
            else:
                changed = ", ".join(
                    k.removeprefix("stage:") for k in changed_inputs(record["inputs"], inputs)
                )
                self._log(f"{prefix}: inputs changed ({changed}), re-running")
                record = None
        else:
            self._log(f"{prefix}: running")
        if record is None:
            record = self._compute(stage, path, inputs, inputs_hash, prefix)
        self.records[stage.name] = record
        self.durations[stage.name] = record["seconds"]
        return record["result"]

    def _compute(
        self, stage: Stage, path: Path, inputs: dict[str, Any], inputs_hash: str, prefix: str
    ) -> dict[str, Any]:
        if stage.scratch is not None:
            self._prepare_scratch(stage.scratch, inputs_hash, prefix)
        upstream = {name: self.records[name]["result"] for name in stage.after}
        view = PresetView(self.preset, stage.fields, stage.name)
        start = time.perf_counter()
        with self.reading(view) if self.reading is not None else nullcontext():
            result = stage.fn(upstream)
        record = {
            "result": result,
            "seconds": time.perf_counter() - start,
            "schema_version": SCHEMA_VERSION,
            "inputs": inputs,
            "inputs_hash": inputs_hash,
            "run_id": uuid.uuid4().hex,
        }
        write_json_atomically(path, record)
        if stage.scratch is not None:
            shutil.rmtree(stage.scratch, ignore_errors=True)
        self._log(f"{prefix}: finished in {record['seconds']:.1f} s")
        return record

    def _prepare_scratch(self, scratch: Path, inputs_hash: str, prefix: str) -> None:
        """Keep the partial work in ``scratch`` only where it was computed from these inputs."""
        marker = scratch / SCRATCH_HASH_FILE
        if scratch.exists() and not marker.exists():
            self._log(f"{prefix}: kept partial work in {scratch} predates recorded inputs; resumed from it")
        elif scratch.exists() and marker.read_text().strip() != inputs_hash:
            self._log(f"{prefix}: partial work in {scratch} is for other inputs; removed")
            shutil.rmtree(scratch)
        scratch.mkdir(parents=True, exist_ok=True)
        marker.write_text(inputs_hash + "\n")

    def _log(self, line: str) -> None:
        stamped = f"{time.strftime('%H:%M:%S')} {line}"
        print(stamped, flush=True)
        with self.log_path.open("a") as handle:
            handle.write(stamped + "\n")
