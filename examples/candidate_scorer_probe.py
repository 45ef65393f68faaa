"""Can a scorer learned from Monte-Carlo outcomes pick a decision's succeeding candidates?

    python examples/candidate_scorer_probe.py --checkpoint <pretrained_model> [--task r1lite_pick_place] \
        [--row rank_mc_oracle_wide] [--setting ood] [--train_episodes 120] [--held_out_episodes 40] \
        [--mc_draws 1] [--mc_horizon_chunks H] [--decisions_cache PATH] \
        [--output outputs/benchmarks/candidate_scorer_probe.json]

The MC oracle row (bench/studies/oracle.py) runs on the value seeds (never the validation or test seeds): the
first ``train_episodes`` label the candidates of every decision with the outcome of the base policy's
continuation, the next ``held_out_episodes`` test the scorers. A scorer ranks one decision's N candidates;
it is read on the held-out decisions where some but not all candidates succeed ("mixed"), by the success
of the candidate it ranks first and by its within-decision AUROC. The scorers: the policy's own sample
(candidate 0), the learned energy E_ctrl, the closest copy, and an MLP on (z_t, z_pred(A) - z_t,
A - A_0, A) trained on the labelled decisions per candidate (BCE) or per decision (listwise softmax).
Beside them, a fallback's two halves: how well candidate 0's failure can be told, and how often a copy
rescues a decision where it fails (``own_sample_failure``).

With ``--mc_draws K`` (K >= 2) every candidate's label is the mean of K continuations, and the probe
measures the ceiling of any candidate scorer: the candidates ranked by the mean of half the draws, read on
the mean of the other half (both ways, averaged), against candidate 0 read on the same halves. A scorer
that knew each candidate's success probability as well as K/2 continuations do gets that top-1; with
K = 1 labels alone a gap between it and candidate 0 cannot be told from label noise.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lerobot_fbwm.bench.pipeline import make_env_config
from lerobot_fbwm.bench.presets import OOD_JOINT_NOISE_STD, VALUE_SEED
from lerobot_fbwm.bench.studies.oracle import MonteCarloDecision, auroc, evaluate_mc_rows
from lerobot_fbwm.bench.studies.rows import MC_ROWS
from lerobot_fbwm.bench.studies.value_rows import VALUE_SPLIT_OFFSET
from lerobot_fbwm.sim.rollouts import PolicyEvaluator


def within_concordance(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """P(of two candidates whose labels differ, the better one scores higher), score ties counting 1/2:
    the AUROC for 0/1 labels, and its graded form for labels that are means of K draws (where a
    decision can be mixed with no label above 1/2). None when every label is the same."""
    better = labels[:, None] > labels[None, :]
    if not better.any():
        return None
    gap = scores[:, None] - scores[None, :]
    return float(((gap > 0) + 0.5 * (gap == 0))[better].mean())


def mixed_decisions(success: np.ndarray) -> np.ndarray:
    """(decisions,) whether a decision's candidates differ in their label (some but not all succeed, for
    0/1 labels; for means of K draws a decision whose candidates all scored 1/2 is not mixed)."""
    return success.max(1) > success.min(1)


def ranking_metrics(success: np.ndarray, scores: np.ndarray) -> dict[str, Any]:
    """``success`` and ``scores``: (decisions, N). Top-1 success (the candidate ranked first, ties to the
    lowest index) on the mixed decisions and on all; the mean within-decision AUROC on the mixed ones."""
    mixed = mixed_decisions(success)
    top1 = success[np.arange(len(success)), scores.argmax(1)]
    within = [within_concordance(s, y) for s, y in zip(scores[mixed], success[mixed], strict=True)]
    return {
        "decisions": int(len(success)),
        "mixed_decisions": int(mixed.sum()),
        "top1_success_mixed": float(top1[mixed].mean()) if mixed.any() else None,
        "top1_success_all": float(top1.mean()) if len(top1) else None,
        "within_auroc_mixed": float(np.mean(within)) if within else None,
    }


def own_sample_scores(decisions: int, num: int) -> np.ndarray:
    """(decisions, N) scores that rank candidate 0, the policy's own sample, first."""
    return np.tile(np.r_[1.0, np.zeros(num - 1)], (decisions, 1))


def split_half_metrics(decisions: Sequence[MonteCarloDecision]) -> dict[str, dict[str, Any]]:
    """Rank by the mean of one half of each candidate's draws, read on the other half (both ways,
    averaged); candidate 0 read on the same halves. Ties rank the lowest index first (candidate 0)."""
    draws = np.stack([d.draw_success for d in decisions]).astype(np.float64)  # (decisions, N, K)
    half = draws.shape[-1] // 2
    if half < 1:
        raise ValueError("The split-half ceiling needs --mc_draws >= 2.")
    halves = draws[..., :half].mean(-1), draws[..., half : 2 * half].mean(-1)
    first = own_sample_scores(len(draws), draws.shape[1])

    def averaged(found: list[dict[str, Any]]) -> dict[str, Any]:
        out = dict(found[0])
        for key in ("mixed_decisions", "top1_success_mixed", "top1_success_all", "within_auroc_mixed"):
            values = [f[key] for f in found if f[key] is not None]
            out[key] = float(np.mean(values)) if values else None
        return out

    return {
        f"MC mean of {half} other draw(s) (the ceiling)": averaged(
            [ranking_metrics(halves[1], halves[0]), ranking_metrics(halves[0], halves[1])]
        ),
        "candidate 0, read on the same halves": averaged(
            [ranking_metrics(halves[1], first), ranking_metrics(halves[0], first)]
        ),
    }


def candidate_features(decisions: Sequence[MonteCarloDecision]) -> tuple[torch.Tensor, torch.Tensor]:
    """(decisions * N, F) features per candidate and (decisions * N,) MC success."""
    rows, labels = [], []
    for d in decisions:
        chunks = d.chunks.reshape(len(d.chunks), -1)
        latent = np.broadcast_to(d.latent, d.predicted.shape)
        rows.append(np.concatenate([latent, d.predicted - latent, chunks - chunks[0], chunks], axis=1))
        labels.append(d.success)
    return torch.as_tensor(np.concatenate(rows), dtype=torch.float32), torch.as_tensor(
        np.concatenate(labels), dtype=torch.float32
    )


def fit_scorer(
    features: torch.Tensor, success: torch.Tensor, num: int, listwise: bool, args: argparse.Namespace
) -> Callable[[torch.Tensor], np.ndarray]:
    """An MLP candidate scorer; ``listwise``: softmax over a decision's candidates against its successes
    (mixed decisions only), else BCE per candidate. Features are standardised with the training stats."""
    torch.manual_seed(args.seed)
    mean, std = features.mean(0), features.std(0) + 1e-6
    x = (features - mean) / std
    model = nn.Sequential(
        nn.Linear(x.shape[1], args.hidden), nn.ReLU(), nn.Linear(args.hidden, args.hidden), nn.ReLU(),
        nn.Linear(args.hidden, 1),
    )  # fmt: skip
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=args.weight_decay)
    grouped = success.reshape(-1, num)
    mixed = torch.as_tensor(mixed_decisions(grouped.numpy()))
    for _ in range(args.epochs):
        logits = model(x).squeeze(-1)
        if listwise:
            if not mixed.any():
                break
            target = grouped[mixed] / grouped[mixed].sum(1, keepdim=True)
            loss = -(target * torch.log_softmax(logits.reshape(-1, num)[mixed], 1)).sum(1).mean()
        else:
            loss = nn.functional.binary_cross_entropy_with_logits(logits, success)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def score(found: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            return model((found - mean) / std).squeeze(-1).reshape(-1, num).numpy()

    return score


def own_sample_failure(
    train: tuple[torch.Tensor, torch.Tensor],
    held: tuple[torch.Tensor, torch.Tensor],
    args: argparse.Namespace,
) -> dict[str, Any]:
    """Can a fallback tell when the policy's own sample (candidate 0) fails, and would a copy rescue it?

    An MLP on candidate 0's features (as the candidate scorers see them) is fit to its failure (mean success
    below 1/2) on the training decisions and read on the held-out ones by AUROC. Beside it: what switching
    can win there, a random copy's success where candidate 0 fails (and where it succeeds), and the best
    copy's. ``train``, ``held``: the decisions' ``candidate_features``."""
    num = args.candidates
    (x_train, y_train), (x_held, y_held) = train, held
    fails_train, fails_held = y_train[::num] < 0.5, y_held[::num] < 0.5
    success = y_held.reshape(-1, num).numpy()
    detector = fit_scorer(x_train[::num], fails_train.float(), 1, False, args)
    copies = success[:, 1:]
    fails = fails_held.numpy()

    def mean(values: np.ndarray) -> float | None:
        return float(values.mean()) if values.size else None

    return {
        "decisions_where_it_fails": mean(fails.astype(float)),
        "failure_auroc_held_out": auroc(detector(x_held[::num])[:, 0], fails),
        "failure_auroc_its_training_decisions": auroc(detector(x_train[::num])[:, 0], fails_train.numpy()),
        "random_copy_success_where_it_fails": mean(copies[fails]),
        "random_copy_success_where_it_succeeds": mean(copies[~fails]),
        "best_copy_success_where_it_fails": mean(copies[fails].max(1)) if fails.any() else None,
    }


def collect(
    evaluator: PolicyEvaluator, args: argparse.Namespace, seeds: list[int]
) -> tuple[list[MonteCarloDecision], float]:
    """The MC row's decisions on ``seeds`` and the row's own (live) success rate there."""
    rows = evaluate_mc_rows(
        evaluator,
        args.setting,
        seeds,
        {"guidance_form": "step"},
        args.candidates,
        args.candidate_noise,
        draws=args.mc_draws,
        horizon_chunks=args.mc_horizon_chunks,
        rows=[MC_ROWS[args.row]],
        keep_candidates=True,
    )
    found = rows[args.row]
    return found["decisions"], float(np.mean(found["successes"]))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--task", default="r1lite_pick_place")
    parser.add_argument("--row", default="rank_mc_oracle_wide", choices=sorted(MC_ROWS))
    parser.add_argument("--setting", default="ood", choices=["id", "ood"])
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--candidate_noise", type=float, default=0.1)
    parser.add_argument("--train_episodes", type=int, default=120)
    parser.add_argument("--held_out_episodes", type=int, default=40)
    parser.add_argument(
        "--mc_draws", type=int, default=1, help="continuations per candidate (its label: the mean)"
    )
    parser.add_argument(
        "--mc_horizon_chunks",
        type=int,
        default=None,
        help="continue this many chunks (default: to the episode's end)",
    )
    parser.add_argument(
        "--learning_curve",
        type=lambda text: [float(share) for share in text.split(",")],
        default=[],
        help="comma-separated shares of the training decisions to fit the MLPs on too (e.g. 0.125,0.25,0.5)",
    )
    parser.add_argument("--batch_size", type=int, default=10)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--weight_decay", type=float, default=1e-2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/candidate_scorer_probe.json"))
    parser.add_argument(
        "--decisions_cache",
        type=Path,
        default=None,
        help="pickle of the labelled decisions: written after the MC rows ran, read instead of running them",
    )
    args = parser.parse_args(argv)

    first = VALUE_SEED + VALUE_SPLIT_OFFSET[args.setting]
    train_seeds = list(range(first, first + args.train_episodes))
    held_seeds = list(range(train_seeds[-1] + 1, train_seeds[-1] + 1 + args.held_out_episodes))
    noise = OOD_JOINT_NOISE_STD if args.setting == "ood" else 0.0
    start = time.perf_counter()
    # The labels are the expensive part (an hour at K = 4): cached with what produced them.
    labelled_by = {
        key: str(getattr(args, key))
        for key in (
            "checkpoint",
            "task",
            "row",
            "setting",
            "candidates",
            "candidate_noise",
            "mc_draws",
            "mc_horizon_chunks",
        )
    } | {"train_seeds": train_seeds, "held_out_seeds": held_seeds}
    from_cache = args.decisions_cache is not None and args.decisions_cache.exists()
    if from_cache:
        cached = pickle.loads(args.decisions_cache.read_bytes())
        if cached["labelled_by"] != labelled_by:
            raise ValueError(
                f"{args.decisions_cache} holds decisions labelled by {cached['labelled_by']}, not {labelled_by}."
            )
        (train, train_rate), (held, held_rate) = cached["train"], cached["held_out"]
    else:
        evaluator = PolicyEvaluator(
            args.checkpoint, {args.setting: make_env_config(args.task, noise)}, args.batch_size
        )
        try:
            (train, train_rate), (held, held_rate) = (
                collect(evaluator, args, train_seeds),
                collect(evaluator, args, held_seeds),
            )
        finally:
            evaluator.close()
        if args.decisions_cache is not None:
            args.decisions_cache.parent.mkdir(parents=True, exist_ok=True)
            payload = {
                "labelled_by": labelled_by,
                "train": (train, train_rate),
                "held_out": (held, held_rate),
            }
            args.decisions_cache.write_bytes(pickle.dumps(payload))
    num = args.candidates
    x_train, y_train = candidate_features(train)
    x_held, y_held = candidate_features(held)
    success = y_held.reshape(-1, num).numpy()
    chunks = np.stack([d.chunks.reshape(num, -1) for d in held])
    scorers = {
        "candidate 0 (the policy's sample)": own_sample_scores(len(held), num),
        "-E_ctrl (learned energy)": -np.stack([d.learned_energy for d in held]),
        "closest copy, -|A - A_0|": -np.linalg.norm(chunks - chunks[:, :1], axis=2),
    }
    for listwise in (False, True):
        name = f"MLP on MC labels ({'listwise' if listwise else 'BCE'})"
        scorer = fit_scorer(x_train, y_train, num, listwise, args)
        scorers[name] = scorer(x_held)
        scorers[name + ", its training decisions"] = scorer(x_train)
    # Does more labelled data help? The same scorers fit on the first share of the training decisions (in
    # the order they were taken, so about the first share of the training episodes), read on all held out.
    learning_curve = []
    for share in args.learning_curve:
        decisions = max(1, round(share * len(train)))
        point: dict[str, Any] = {"share": share, "training_decisions": decisions}
        for listwise in (False, True):
            scorer = fit_scorer(x_train[: decisions * num], y_train[: decisions * num], num, listwise, args)
            point["listwise" if listwise else "BCE"] = ranking_metrics(success, scorer(x_held))
        learning_curve.append(point)
    metrics = {}
    for name, scores in scorers.items():
        labels = y_train.reshape(-1, num).numpy() if name.endswith("training decisions") else success
        metrics[name] = ranking_metrics(labels, scores)
    if args.mc_draws >= 2:
        metrics.update(split_half_metrics(held))
    mixed = mixed_decisions(success)
    report = {
        "checkpoint": str(args.checkpoint),
        "task": args.task,
        "row": args.row,
        "setting": args.setting,
        "candidates": num,
        "candidate_noise": args.candidate_noise,
        "mc_draws": args.mc_draws,
        "mc_horizon_chunks": args.mc_horizon_chunks,
        "decisions_from_cache": from_cache,
        "mc_row_success": {"train": train_rate, "held_out": held_rate},
        "train_seeds": [train_seeds[0], train_seeds[-1]] if train_seeds else [],
        "held_out_seeds": [held_seeds[0], held_seeds[-1]] if held_seeds else [],
        "train_decisions": len(train),
        "held_out_decisions": len(held),
        "random_pick_success_mixed": float(success[mixed].mean()) if mixed.any() else None,
        "scorers": metrics,
        "learning_curve": learning_curve,
        "own_sample_failure": own_sample_failure((x_train, y_train), (x_held, y_held), args),
        "seconds": time.perf_counter() - start,
    }
    print(
        f"{args.row} on {args.task} ({args.setting}), {len(train)} training / {len(held)} held-out decisions"
    )
    print(f"{'scorer':52s} | top-1 success (mixed) | top-1 (all) | within AUROC (mixed)")

    def fmt(value: float | None) -> str:
        return "—" if value is None else f"{value:.3f}"

    print(f"{'random pick':52s} | {fmt(report['random_pick_success_mixed']):>21s} |")
    for name, found in metrics.items():
        print(
            f"{name:52s} | {fmt(found['top1_success_mixed']):>21s} | {fmt(found['top1_success_all']):>11s} | "
            f"{fmt(found['within_auroc_mixed'])}"
        )
    fallback = report["own_sample_failure"]
    print(
        f"candidate 0 fails in {fmt(fallback['decisions_where_it_fails'])} of the held-out decisions; an MLP on its "
        f"features tells which at AUROC {fmt(fallback['failure_auroc_held_out'])}; a random copy succeeds in "
        f"{fmt(fallback['random_copy_success_where_it_fails'])} of those, the best copy in "
        f"{fmt(fallback['best_copy_success_where_it_fails'])}"
    )
    for point in learning_curve:
        print(
            f"learning curve, {point['training_decisions']:4d} training decisions: top-1 success (mixed) "
            f"BCE {fmt(point['BCE']['top1_success_mixed'])}, listwise {fmt(point['listwise']['top1_success_mixed'])}"
        )
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
