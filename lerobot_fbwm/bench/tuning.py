"""The per-method coordinate search of the guidance hyper-parameters (pure: no policy, no env).

The caller supplies the options of every guidance field and a ``score(candidate) -> float`` callback
(the bench: validation success over the OOD validation seeds). The search:

1. scores strength 0 (the unguided policy) once, when the grid holds it;
2. scores the (strength, tau_g) grid, strengths and tau_g each from weak to strong, the other fields
   at their first option;
3. varies each further tuned field in turn, in the order given, around the best point so far.

Only a strictly better score replaces the best point, so ties go to the weaker (earlier) setting.
The chosen point is the best *guided* one (strength > 0); ``no_gain`` says that it does not beat
strength 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

STEPS_FIELD = "guided_denoising_steps"


def _unique(options: Sequence[Any]) -> list[Any]:
    return list(dict.fromkeys(options))


def _check(values: Mapping[str, Sequence[Any]], fields: Sequence[str], strength_field: str) -> None:
    if tuple(fields[:2]) != (strength_field, STEPS_FIELD):
        raise ValueError(f"Tuned fields must start with ({strength_field!r}, {STEPS_FIELD!r}), got {fields}.")
    missing = [f for f in fields if not values.get(f)]
    if missing:
        raise ValueError(f"No options for the tuned fields {missing}.")
    if not any(v > 0 for v in values[strength_field]):
        raise ValueError(
            f"The {strength_field} grid needs a strength > 0, got {list(values[strength_field])}."
        )


def search_size(values: Mapping[str, Sequence[Any]], fields: Sequence[str], strength_field: str) -> int:
    """How many candidates ``coordinate_search`` scores (for a progress bar's total)."""
    _check(values, fields, strength_field)
    strengths = _unique(values[strength_field])
    guided = sum(1 for v in strengths if v > 0)
    # A later field's first option is the current best's value, already scored.
    others = sum(len(_unique(values[f])) - 1 for f in fields[2:])
    return int(0.0 in strengths) + guided * len(_unique(values[STEPS_FIELD])) + others


def coordinate_search(
    values: Mapping[str, Sequence[Any]],
    fields: Sequence[str],
    score: Callable[[dict[str, Any]], float],
    strength_field: str,
) -> dict[str, Any]:
    """Coordinate search over ``fields`` (``strength_field`` and ``guided_denoising_steps`` first).

    ``values``: the options of every field a candidate sets; fields that are not tuned stay at their
    first option. ``score`` gets the full candidate (every field of ``values``).

    Returns ``grid`` (one row per scored candidate, in visiting order: the tuned fields and
    ``validation_success``), ``best`` (the chosen candidate), ``validation_success`` (its score),
    ``strength_zero_success`` (None when 0 is not in the grid) and ``no_gain``.
    """
    _check(values, fields, strength_field)
    options = {name: _unique(opts) for name, opts in values.items()}
    options[strength_field] = sorted(options[strength_field])
    options[STEPS_FIELD] = sorted(options[STEPS_FIELD])
    guided_strengths = [v for v in options[strength_field] if v > 0]
    best = {name: opts[0] for name, opts in options.items()}
    best[strength_field] = guided_strengths[0]
    best_score = -math.inf
    grid: list[dict[str, Any]] = []
    scored: set[tuple] = set()

    def visit(candidate: dict[str, Any]) -> float:
        scored.add(tuple(sorted(candidate.items())))
        rate = float(score(dict(candidate)))
        grid.append({**{k: candidate[k] for k in fields}, "validation_success": rate})
        return rate

    zero_score = visit({**best, strength_field: 0.0}) if 0.0 in options[strength_field] else None
    stages = [[{strength_field: s, STEPS_FIELD: n} for s in guided_strengths for n in options[STEPS_FIELD]]]
    stages += [[{name: v} for v in options[name]] for name in fields[2:]]
    for stage in stages:
        for change in stage:
            candidate = {**best, **change}
            if tuple(sorted(candidate.items())) in scored:
                continue
            rate = visit(candidate)
            if rate > best_score:
                best, best_score = candidate, rate
    return {
        "grid": grid,
        "best": best,
        "validation_success": best_score,
        "strength_zero_success": zero_score,
        "no_gain": zero_score is not None and best_score <= zero_score,
    }
