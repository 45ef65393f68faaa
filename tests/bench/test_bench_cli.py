"""`lerobot-fbwm-bench`'s draccus config and the bench's table of methods (no policy, no env)."""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

import pytest

from lerobot_fbwm.bench import methods
from lerobot_fbwm.bench.cli import BenchConfig, PresetOverrides, parse_config
from lerobot_fbwm.bench.presets import PRESETS, BenchPreset


def test_flags_override_the_preset_lists_and_booleans_included(tmp_path):
    cfg = parse_config(
        [
            "--preset=full",
            "--task=fetch_pick_place",
            f"--output_dir={tmp_path}",
            "--guidance_strengths=[0,0.1]",
            "--guided_denoising_steps=[3]",
            "--rollout_baselines=false",
            "--train_steps=10",
            "--guidance_form=score",
            "--progress=false",
        ]
    )
    assert cfg.output_dir == tmp_path and cfg.task == "fetch_pick_place" and cfg.progress is False
    preset = cfg.resolved_preset()
    assert preset.guidance_strengths == [0.0, 0.1] and preset.guided_denoising_steps == [3]
    assert preset.rollout_baselines is False and preset.train_steps == 10 and preset.guidance_form == "score"
    # Everything not given keeps the preset's value.
    full = PRESETS["full"]
    assert preset.betas == full.betas and preset.num_demos == full.num_demos
    assert preset.retrain_steps == full.retrain_steps


def test_config_file_overrides_and_flags_win(tmp_path):
    overrides = tmp_path / "overrides.json"
    overrides.write_text(json.dumps({"train_steps": 50, "betas": [0.1], "eval_episodes": 7}))
    cfg = parse_config([f"--output_dir={tmp_path}", f"--config={overrides}", "--train_steps=20"])
    preset = cfg.resolved_preset()
    assert (preset.train_steps, preset.betas, preset.eval_episodes) == (20, [0.1], 7)
    overrides.write_text(json.dumps({"train_step": 50}))
    with pytest.raises(ValueError, match="unknown preset fields"):
        parse_config([f"--output_dir={tmp_path}", f"--config={overrides}"]).resolved_preset()


def _refusal(argv: list[str]) -> str:
    """The reason a config is refused (draccus wraps __post_init__'s ValueError in its ParsingError)."""
    with pytest.raises(Exception) as info:  # noqa: B017  (draccus' own error type wraps the ValueError)
        parse_config(argv)
    cause = info.value if isinstance(info.value, ValueError) else info.value.__cause__
    assert isinstance(cause, ValueError), info.value
    return str(cause)


def test_bad_flags_are_refused(tmp_path):
    assert "--output_dir" in _refusal(["--preset=quick"])
    assert "Unknown --preset='huge'" in _refusal([f"--output_dir={tmp_path}", "--preset=huge"])
    assert "Unknown --task='pusht'" in _refusal([f"--output_dir={tmp_path}", "--task=pusht"])
    # draccus takes a list as one value: the old space-separated form is an error, not a silent drop.
    with pytest.raises(SystemExit):
        parse_config([f"--output_dir={tmp_path}", "--guidance_strengths", "0", "0.1"])


def test_every_preset_field_has_a_flag():
    preset_fields = {f.name for f in dataclasses.fields(BenchPreset)}
    assert {f.name for f in dataclasses.fields(PresetOverrides)} == preset_fields
    own = {f.name for f in dataclasses.fields(BenchConfig)} - preset_fields
    assert own == {"output_dir", "preset", "task", "config", "analysis", "progress", "train_seeds"}


def test_help_lists_the_flags_with_their_comments(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_config(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "--guidance_strengths" in text and "--rollout_baselines" in text and "--output_dir" in text
    assert "OOD validation episodes per tuning grid point" in text


def test_methods_table_keeps_the_names_labels_and_roles():
    assert list(methods.METHODS) == [
        "base",
        "std_guidance",
        "feedback_wm",
        "ours",
        "rollout_guidance",
        "mixed_bc",
        "filtered_bc",
    ]
    assert methods.METHOD_LABELS["ours"] == "+ Action-aware (ours)"
    assert [m.name for m in methods.tuned_methods()] == ["std_guidance", "feedback_wm", "ours"]
    assert {m.name for m in methods.METHODS.values() if m.guided} == {
        "std_guidance",
        "feedback_wm",
        "ours",
        "rollout_guidance",
    }
    settings = {name: m.settings_from for name, m in methods.METHODS.items()}
    assert settings == {
        "base": "ours",
        "std_guidance": "std_guidance",
        "feedback_wm": "feedback_wm",
        "ours": "ours",
        "rollout_guidance": "std_guidance",
        "mixed_bc": "ours",
        "filtered_bc": "ours",
    }
    baselines = {m.name: m for m in methods.rollout_baselines()}
    assert set(baselines) == {"rollout_guidance", "mixed_bc", "filtered_bc"}
    assert all(m.checkpoint == m.name for m in baselines.values())
    assert {m.checkpoint for m in methods.METHODS.values() if not m.rollout_baseline} == {
        methods.BASE_CHECKPOINT
    }
    assert (
        baselines["filtered_bc"].retraining.data == "success"
        and baselines["mixed_bc"].retraining.data == "all"
    )
    assert baselines["rollout_guidance"].retraining.calibrate_on_demos
    assert "--policy.freeze_base_policy=false" not in baselines["rollout_guidance"].retraining.flags
    assert len(methods.methods_to_run(False)) == 4 and len(methods.methods_to_run(True)) == 7


def test_a_method_s_switches_win_over_tuned_settings():
    std = methods.METHODS["std_guidance"]
    tuned = {"guidance_form": "step", "guidance_step": 0.1, "action_aware_beta": 0.5, "feedback_gain": 0.5}
    assert methods.guidance_for(std, tuned) == {**tuned, "guidance": "open_loop", "action_aware_beta": 0.0}
    with pytest.raises(TypeError):
        std.guidance["guidance"] = "off"  # the table is read-only
    with pytest.raises(ValueError, match="either tuned_fields or a tuning_source"):
        methods.Method("x", "X", {"guidance": "off"})


def test_readme_bench_commands_parse():
    """Every `lerobot-fbwm-bench` command line in the README and docs parses with the current flags."""
    root = Path(__file__).resolve().parents[2]
    lines = []
    for doc in (root / "README.md", *sorted((root / "docs" / "results").glob("*.md"))):
        text = doc.read_text().replace("\\\n", " ")
        lines += [
            line for line in text.splitlines() if "lerobot-fbwm-bench --" in line and "--output_dir" in line
        ]
    assert len(lines) >= 4
    for line in lines:
        command = line.split("lerobot-fbwm-bench", 1)[1].split("#", 1)[0].split("`", 1)[0]
        parse_config(shlex.split(command))  # as a shell reads it: --train_seeds='[0,1,2]' unquoted


def test_the_monte_carlo_rows_are_named_from_the_oracle_table(tmp_path):
    from lerobot_fbwm.bench.pipeline import Benchmark
    from lerobot_fbwm.bench.studies.rows import MC_ROWS

    # The main job runs the own-sample row only (its time); the long presets run both.
    assert PRESETS["quick"].mc_rows == ["rank_mc_oracle"]
    assert PRESETS["regime"].mc_rows == PRESETS["full"].mc_rows == list(MC_ROWS)
    cfg = parse_config([f"--output_dir={tmp_path}", "--mc_rows=[rank_mc_oracle_wide]"])
    assert cfg.resolved_preset().mc_rows == ["rank_mc_oracle_wide"]
    for rows, reason in ((["rank_mc_wide"], "rank_mc_wide is not one"), ([], "needs one or more")):
        preset = PRESETS["quick"].with_overrides(mc_rows=rows)
        with pytest.raises(ValueError, match=reason):
            Benchmark("r1lite_pick_place", "quick", preset, tmp_path, "cmd", progress=False)
    off = PRESETS["quick"].with_overrides(mc_oracle=False, mc_rows=[])
    assert "oracle_mc_ood" not in Benchmark("r1lite_pick_place", "quick", off, tmp_path, "cmd").stage_plan()


def test_value_variants_default_to_both_and_refuse_an_unknown_one(tmp_path):
    assert parse_config([f"--output_dir={tmp_path}"]).resolved_preset().value_variants == ["id", "mixed"]
    chosen = parse_config([f"--output_dir={tmp_path}", "--value_variants=[mixed]"]).resolved_preset()
    assert chosen.value_variants == ["mixed"]
    for bad in ("[ood]", "[]"):
        with pytest.raises(ValueError, match="value_variants"):
            parse_config([f"--output_dir={tmp_path}", f"--value_variants={bad}"]).resolved_preset()
