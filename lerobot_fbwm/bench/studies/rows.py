"""The decomposition's rows, by name: what a row's candidates are and what ranks them. Plain data, so that a
report renders from ``results.json`` without the simulator or torch (bench/studies/oracle.py runs them)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OracleRow:
    """One decomposition row: which candidates (the policy's N samples, or one and N - 1 noisy copies)
    and what ranks them (the true energy from the simulator, or the learned one)."""

    name: str
    label: str
    rank_by: str
    wide: bool


ORACLE_ROWS: dict[str, OracleRow] = {
    r.name: r
    for r in (
        OracleRow("rank_oracle", "policy's N samples, true energy (oracle)", "true", False),
        OracleRow("rank_oracle_wide", "1 sample + N-1 noisy copies, true energy (oracle)", "true", True),
        OracleRow("rank_wm", "policy's N samples, learned energy", "learned", False),
        OracleRow("rank_wm_wide", "1 sample + N-1 noisy copies, learned energy", "learned", True),
    )
}


# The world-model variants whose learned rows the bench adds as ``<row>@<variant>`` (bench/pipeline.py).
WM_VARIANT_LABELS = {
    "online": "online-WM rounds",
    "ensemble": "WM ensemble, disagreement penalty / gate",
}
# The expert retrievals whose rows the bench adds the same way (``--oracle_retrievals``).
RETRIEVAL_VARIANT_LABELS = {
    "latent": "latent retrieval",
    "context": "context retrieval",
}


MC_ROWS: dict[str, OracleRow] = {
    r.name: r
    for r in (
        OracleRow("rank_mc_oracle", "policy's N samples, Monte-Carlo outcome (oracle)", "outcome", False),
        OracleRow(
            "rank_mc_oracle_wide",
            "1 sample + N-1 noisy copies, Monte-Carlo outcome (oracle)",
            "outcome",
            True,
        ),
    )
}


def oracle_row_label(name: str) -> str:
    """``rank_wm_wide``, ``rank_wm_wide@online`` or ``rank_mc_oracle`` -> the table's label."""
    row, _, variant = name.partition("@")
    label = {**ORACLE_ROWS, **MC_ROWS}[row].label
    return f"{label} [{(WM_VARIANT_LABELS | RETRIEVAL_VARIANT_LABELS)[variant]}]" if variant else label


# The value study's variants (bench/studies/value_rows.py runs them): which starts the value's rollouts saw.
# Here, as data, so that the bench's flags are checked without importing torch.
@dataclass(frozen=True)
class ValueVariant:
    name: str
    label: str
    settings: tuple[str, ...]  # the splits ("id", "ood") whose starts its rollouts use


VALUE_VARIANTS = {
    v.name: v
    for v in (
        ValueVariant("id", "rollouts from ID starts only", ("id",)),
        ValueVariant("mixed", "rollouts from ID and perturbed starts", ("id", "ood")),
    )
}
