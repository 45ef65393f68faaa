"""The decomposition study's report sections, from results.json alone (no torch, LeRobot or mujoco): the
oracle and Monte-Carlo rows against Base with the world-model variants' rows and what their stages did,
the headroom and how much of it the learned rows realise, and the retrieved expert frame's goal error."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lerobot_fbwm.bench.stats import SIGNIFICANCE
from lerobot_fbwm.bench.tables import (
    DECOMPOSITION_COLUMNS,
    RANKING_DIAGNOSTIC_COLUMNS,
    fmt,
    markdown_table,
    render,
)
from lerobot_fbwm.bench.targets import oracle_headroom


def _points_text(delta: float) -> str:
    return f"{100 * delta:+.0f} points"


def _significance(entry: Mapping[str, Any]) -> str:
    p = entry.get("mcnemar_p_vs_base")
    return "" if p is None or p < SIGNIFICANCE else ", not significant"


def _headroom_lines(results: Mapping[str, Any]) -> list[str]:
    """One paragraph per split: the headroom (best oracle row - Base) and how much of it the learned rows realise."""
    lines = []
    for split in ("ood", "id"):
        found = oracle_headroom(results, split)
        if not found or "oracle" not in found:
            continue
        best, base = found["oracle"], found["base"]
        text = (
            f"**{split.upper()}** ({fmt(best.get('episodes'))} episodes): Base {base:.2f}; the best oracle row "
            f"({best['label']}) {best['rate']:.2f}, a headroom of {_points_text(found['headroom'])} "
            f"(McNemar p = {fmt(best.get('mcnemar_p_vs_base'))}{_significance(best)})."
        )
        if learned := found.get("learned"):
            text += (
                f" The best learned-energy row ({learned['label']}) reaches {learned['rate']:.2f} "
                f"({_points_text(learned['rate'] - base)}, p = {fmt(learned.get('mcnemar_p_vs_base'))}"
                f"{_significance(learned)})"
            )
            realised = found.get("realised")
            text += (
                f": {100 * realised:.0f} % of the headroom."
                if realised is not None
                else "; there is no headroom to realise."
            )
        lines += [text, ""]
    return lines


def _model_vs_truth_lines(oracle: Mapping[str, Any]) -> list[str]:
    """Whether the learned energy can tell the widened candidates apart (OOD)."""
    wide = (oracle.get("rank_wm_wide") or {}).get("diagnostics") or {}
    error, variance, rho = (
        wide.get(k) for k in ("wm_error_wide", "true_outcome_variance", "spearman_within")
    )
    if error is None or not variance or rho is None:
        return []
    return [
        f"On the widened candidates (OOD) the learned energy ranks them with a within-decision Spearman "
        f"ρ = {rho:.2f} against the true energy (top-1 {fmt(wide.get('top1'))}); its one-step error on the "
        f"noisy copies is {error:.4g}, {error / variance:.2f}× the variance of their true outcomes "
        f"({variance:.4g}), against {fmt(wide.get('wm_error_policy'))} on the policy's own sample.",
        "",
    ]


def _variant_lines(results: Mapping[str, Any]) -> list[str]:
    """What the world-model variants' stages did (``wm_variants``); their rows are in the tables above."""
    variants = results["wm_variants"] or {}
    lines = []
    if online := variants.get("online"):
        lines += [
            "**[online-WM rounds]** (`lerobot-fbwm-online-wm`): each round records the guided policy "
            "(1 sample + N − 1 noisy copies, learned energy) on its own seeds, half ID and half OOD, then "
            "fine-tunes the world model with the policy frozen on the training data plus every round's "
            "rollouts so far, and refits the gate and the gain. One-step error on the round's own rollouts:",
            "",
            "| round | rollouts | their success | WM error before | after |",
            "|---|---|---|---|---|",
        ]
        for index, summary in enumerate(online["rounds"], start=1):
            rollouts = summary["rollouts"]
            lines.append(
                f"| {index} | {fmt(rollouts['episodes'])} | {fmt(rollouts['success_rate'])} | "
                f"{fmt(summary['wm_error_before'])} | {fmt(summary['wm_error_after'])} |"
            )
        lines.append("")
    if ensemble := variants.get("ensemble"):
        lines += [
            f"**[WM ensemble]**: {fmt(ensemble['members'])} world models trained from scratch for "
            f"{fmt(ensemble['steps'])} steps with the policy frozen; ranked by E_ctrl + λ_U U with "
            f"λ_U = {fmt(ensemble['disagreement_penalty'])} and the gate κ = "
            f"{fmt(ensemble['disagreement_gate'])} (`--policy.disagreement_penalty`, "
            "`--policy.disagreement_gate`).",
            "",
        ]
    return lines


def section_decomposition(results: Mapping[str, Any]) -> list[str]:
    oracle = results["oracle"] or {}
    setup = results["oracle_config"] or {}
    lines = ["## Where can guidance win? The simulator as a perfect world model", ""]
    if not oracle:
        return [*lines, "No oracle rows in these results.", ""]
    base = {"label": "— (Base, `guidance=off`)", **setup["base"]}
    entries = [base, *oracle.values()]
    lines += [
        f"Sample-and-rank over N = {fmt(setup['candidates'])} candidate chunks per decision, without "
        "gradient guidance, on the first "
        f"{fmt(setup['episodes'])} test seeds of each split (the same diffusion noise as Base; McNemar "
        "against Base on those episodes). The candidates are the policy's own N samples, or one sample and "
        f"N − 1 copies with N(0, {fmt(setup['candidate_noise'])}²) noise in normalised action units "
        "(`--policy.candidate_noise`). **Oracle** rows rank them by the true energy: each candidate runs in "
        "an exact copy of the simulator state (`bench/studies/oracle.py`; largest observation difference in the "
        f"self-check {fmt(setup['state_copy_max_deviation'])}) and E_ctrl is taken of what the policy's "
        "encoder then observes. They use the simulator and cannot be deployed; they bound what a learned "
        f"world model with this energy can give. Learned rows rank by the energy of Ours' prediction "
        f"(settings tuned for {setup['settings_from']}).",
        "",
        render(DECOMPOSITION_COLUMNS, entries),
        "",
        *_variant_lines(results),
        *_headroom_lines(results),
        "Per row, along its OOD rollouts: the candidates' mean pairwise RMS difference (normalised action "
        "units), the standard deviation of their true energy and the variance of their true outcomes "
        "within a decision, the within-decision Spearman ρ between learned and true energy, how often the "
        "learned argmin is the true one (top-1) and the true energy it gives away (regret), the learned "
        "one-step error (1/D)‖z_pred − z_true‖² on the policy's own candidates and on the noisy copies, "
        "and the AUROC with which an episode's mean true energy, and the energy of its first observed "
        "latent, predict its failure (0.5: no information).",
        "",
        render(RANKING_DIAGNOSTIC_COLUMNS, entries[1:]),
        "",
        *_model_vs_truth_lines(oracle),
    ]
    return lines


def section_retrieval(results: Mapping[str, Any]) -> list[str]:
    """The retrieved expert frame's goal error along Base's OOD rollouts, per expert retrieval."""
    found = results.get("retrieval")
    if not found:
        return []
    rows = [
        [
            name,
            str(entry["latents"]),
            f"{100 * entry['nearest_frame_goal_distance_m']:.1f}",
            f"{100 * entry['nearest_frame_goal_distance_median_m']:.1f}",
            f"{entry['nearest_frame_other_goal_share']:.0%}",
            f"{100 * entry['closest_demo_goal_distance_m']:.1f}",
        ]
        for name, entry in found.items()
        if isinstance(entry, Mapping)
    ]
    headers = ["retrieval", "latents", "goal error, mean (cm)", "median (cm)", "> 5 cm", "closest demo (cm)"]
    return [
        "## Expert retrieval",
        "",
        f"The goal of the expert frame E_ctrl retrieves for each latent Base visits on {found['episodes']} "
        f"OOD episodes, against the episode's own (context: the {found['context_demos']} demo(s) nearest "
        f"in {found['context_source']}); 'closest demo' is the frame whose goal is closest, the floor of any "
        "retrieval.",
        "",
        markdown_table(headers, rows),
        "",
    ]
