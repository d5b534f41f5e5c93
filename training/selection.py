"""Which learned model to keep: the candidate families fitted in turn, the lowest validation multi-step loss kept.

The families (`FAMILIES`), on the same features, targets and normalisation, so their losses
compare:

* ``head``: the linear head on the aero products, fitted in closed form (robust least
  squares), no network;
* ``network``: a network alone (no linear head), trained by `training.fit.optimise`;
* ``head+network``: the fitted head with a network trained on what it leaves.

The networks come in the widths of `GRID_SIZES`. Each candidate's epoch is the one with the
lowest validation loss, the loss training uses (one-step plus ``rollout_weight`` times the
multi-step loss), on the validation flights (`training.dataset.split_flights`: a seeded share
of whole flights, held out of the training flights; the test flights stay out of both). The
candidates are ranked by that epoch's multi-step term alone, the error of the model's own
rollouts over the training windows (what a receding-horizon controller asks of it), and by
the one-step term where it ties (without multi-step windows every candidate's is 0). A
candidate that fits the one-step accelerations better can still predict worse over a horizon:
on the flights of another distribution than the training's, the head's rollouts were 12x
closer to the flights than the best-fitting network's (docs/results_flight_logs.md). The
earlier candidate wins a tie (the cheaper and simpler: the head comes first, then the networks
by size); the winner is kept as fitted, not refitted on the validation flights, whose loss
chose its epoch.

The time budget: the head goes first (it costs the least and always fits); each network then
gets an equal share of what is left of the budget when it starts (`TrainingOptions.time_limit_s`
plans its epochs from its first epoch's time), and one that starts with nothing left is not
fitted. Either way the table says so.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable

FAMILIES = ("head", "network", "head+network")
GRID_SIZES = ((32, 32), (64, 64))
# A 10-minute 50 Hz log trains in about a minute on 2 cores with this budget (docs/results_flight_logs.md).
DEFAULT_BUDGET_S = 60.0


@dataclass(frozen=True)
class Candidate:
    """One model to fit: its family and (for the networks) the hidden layers' widths."""

    family: str
    hidden_sizes: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family: expected one of {FAMILIES}, got {self.family!r}")
        sizes = tuple(self.hidden_sizes)
        if (self.family == "head") != (not sizes):
            raise ValueError(f"hidden_sizes: the {self.family} family needs {'none' if sizes else 'some'}, "
                             f"got {sizes}")  # fmt: skip
        object.__setattr__(self, "hidden_sizes", sizes)

    @property
    def label(self) -> str:
        return self.family if not self.hidden_sizes else f"{self.family} {'x'.join(map(str, self.hidden_sizes))}"

    def config(self, base):
        """``base`` (a `LearnedModelConfig` or `TranslationalConfig`) made into this candidate."""
        changes = {"linear_head": self.family != "network", "hidden_sizes": self.hidden_sizes}
        features = getattr(base, "features", None)
        if features is not None and changes["linear_head"] and "aero_products" not in features:
            changes["features"] = tuple(features) + ("aero_products",)
        return dataclasses.replace(base, **changes)


def candidate_grid(family: str | None = None, hidden_sizes: tuple[int, ...] | None = None, *,
                   head_alone: bool = True) -> tuple[Candidate, ...]:  # fmt: skip
    """The candidates to fit, the head first, then the networks by size.

    Args:
        family: one family only (None: every family).
        hidden_sizes: one width only; () means no network (the head). Without a family, given
            widths mean the head with a network of those widths on top, () the head alone.
        head_alone: whether the head alone can be the model (not in the full form, whose
            network gives the accelerations themselves).
    """
    if family is not None and family not in FAMILIES:
        raise ValueError(f"family: expected one of {FAMILIES}, got {family!r}")
    if hidden_sizes is not None:
        hidden_sizes = tuple(hidden_sizes)
        if family is None:
            family = "head+network" if hidden_sizes else "head"
        elif family == "head" and hidden_sizes:
            raise ValueError(f"hidden_sizes: the head family has no network, got {hidden_sizes}")
        elif family != "head" and not hidden_sizes:
            raise ValueError(f"hidden_sizes: the {family} family needs a network, got 0")
    families = FAMILIES if family is None else (family,)
    if not head_alone:
        if families == ("head",):
            raise ValueError("family: the head alone cannot give the accelerations of the full form")
        families = tuple(f for f in families if f != "head")
    sizes = GRID_SIZES if not hidden_sizes else (hidden_sizes,)
    heads = [Candidate("head")] if "head" in families else []
    networks = [Candidate(f, s) for s in sizes for f in families if f != "head"]
    return tuple(heads + networks)


@dataclass(frozen=True)
class CandidateResult:
    """How one candidate fared.

    Attributes:
        candidate: what was fitted.
        validation_loss: at its selected epoch (None where not fitted); one_step, multi_step: its terms.
        fit_time_s: its wall time, data preparation included.
        epochs_run, epochs_planned, epochs_asked: the epochs done, planned within its share of
            the budget, and asked for (0 for the head, fitted in closed form).
        cut_short: the budget gave it fewer epochs than asked.
        skipped: the budget was spent before it started; not fitted.
        time_limit_s: its share of the budget (None: no limit).
    """

    candidate: Candidate
    validation_loss: float | None
    validation_one_step: float | None
    validation_multi_step: float | None
    fit_time_s: float
    epochs_run: int
    epochs_planned: int
    epochs_asked: int
    cut_short: bool
    skipped: bool
    time_limit_s: float | None

    def to_dict(self) -> dict:
        return {"family": self.candidate.family, "hidden_sizes": list(self.candidate.hidden_sizes),
                "label": self.candidate.label, "validation_loss": self.validation_loss,
                "validation_one_step": self.validation_one_step, "validation_multi_step": self.validation_multi_step,
                "fit_time_s": self.fit_time_s, "epochs_run": self.epochs_run, "epochs_planned": self.epochs_planned,
                "epochs_asked": self.epochs_asked, "cut_short": self.cut_short, "skipped": self.skipped,
                "time_limit_s": self.time_limit_s}  # fmt: skip

    def row(self) -> str:
        """One line of the candidate table."""
        if self.skipped:
            return f"  {self.candidate.label:22s} {'-':>10s} {'-':>10s} {'-':>10s} {'-':>9s}   not fitted: budget spent"
        epochs = "closed form" if not self.candidate.hidden_sizes else f"{self.epochs_run}/{self.epochs_asked} epochs"
        cut = " (cut short by the budget)" if self.cut_short else ""
        return (f"  {self.candidate.label:22s} {self.validation_loss:10.4g} {self.validation_one_step:10.4g} "
                f"{self.validation_multi_step:10.4g} {self.fit_time_s:8.1f}s   {epochs}{cut}")


TABLE_HEADER = f"  {'candidate':22s} {'val loss':>10s} {'one-step':>10s} {'multi-step':>10s} {'fit time':>9s}   epochs"


@dataclass(frozen=True)
class Selection:
    """The candidate table and the choice.

    Attributes:
        results: every candidate's `CandidateResult`, in the order fitted.
        chosen: index of the kept one in ``results``.
        budget_s: the time budget (0: none).
        forced: one family (or one width) was asked for.
    """

    results: tuple[CandidateResult, ...]
    chosen: int
    budget_s: float
    forced: bool

    @property
    def chosen_candidate(self) -> Candidate:
        return self.results[self.chosen].candidate

    def choice_line(self) -> str:
        kept = self.results[self.chosen]
        if len(self.results) == 1:
            return f"model: {kept.candidate.label}, as asked (validation loss {kept.validation_loss:.4g})"
        return (f"chosen: {kept.candidate.label}, the lowest validation multi-step loss "
                f"({kept.validation_multi_step:.4g}) of {len(self.results)} candidates; kept as fitted")  # fmt: skip

    def lines(self) -> tuple[str, ...]:
        return (TABLE_HEADER, *(r.row() for r in self.results), self.choice_line())

    def to_dict(self) -> dict:
        return {"rule": "lowest validation multi-step loss on the validation flights (then the one-step loss); "
                        "each candidate at its epoch of lowest one-step + rollout_weight x multi-step; "
                        "the earlier candidate on a tie; kept as fitted",
                "budget_s": self.budget_s, "forced": self.forced, "chosen": self.chosen,
                "chosen_label": self.chosen_candidate.label, "candidates": [r.to_dict() for r in self.results]}


def select_model(
    candidates: tuple[Candidate, ...],
    fit: Callable,
    base_config,
    options,
    budget_s: float = DEFAULT_BUDGET_S,
    on_result: Callable[[CandidateResult], None] | None = None,
):
    """Fit each candidate in turn within the budget and keep the one with the lowest validation
    multi-step loss (then one-step loss; see the module docstring).

    Args:
        candidates: from `candidate_grid`, in the order to fit them.
        fit: ``fit(config, options) -> (model, TrainingReport)``, e.g. `training.fit.train_model`
            on the flights; every call must split the flights alike (same seed and fractions).
        base_config: the config the candidates are made from (`Candidate.config`).
        options: how to train (`training.fit.TrainingOptions`); each network's ``time_limit_s`` is
            its share of the budget.
        budget_s: seconds for all the fits together (0: no limit).
        on_result: called with each `CandidateResult` as soon as it is known (to print it).

    Returns:
        (model, report, `Selection`): the kept candidate's model and `TrainingReport`.
    """
    if not candidates:
        raise ValueError("candidates: expected at least one")
    if not (isinstance(budget_s, (int, float)) and math.isfinite(budget_s) and budget_s >= 0):
        raise ValueError(f"budget: expected seconds >= 0 (0: no limit), got {budget_s!r}")
    start = time.perf_counter()
    results, kept = [], None
    for index, candidate in enumerate(candidates):
        networks_left = sum(1 for c in candidates[index:] if c.hidden_sizes)
        share = None
        if budget_s and candidate.hidden_sizes:
            share = (budget_s - (time.perf_counter() - start)) / networks_left
        if share is not None and share <= 0:
            result = CandidateResult(candidate, None, None, None, 0.0, 0, 0, options.epochs, True, True, 0.0)
        else:
            began = time.perf_counter()
            model, report = fit(candidate.config(base_config),
                                dataclasses.replace(options, time_limit_s=share or 0.0))  # fmt: skip
            best = report.best_epoch
            asked = options.epochs if candidate.hidden_sizes else 0
            result = CandidateResult(
                candidate, report.validation_loss[best], report.validation_one_step[best],
                report.validation_rollout[best], time.perf_counter() - began, report.epochs_run if asked else 0,
                report.epochs_planned, asked, report.cut_by_time_limit, False, share)  # fmt: skip
            if kept is None or _score(result) < _score(results[kept]):
                kept, kept_model, kept_report = index, model, report
        results.append(result)
        if on_result is not None:
            on_result(result)
    forced = len(candidates) == 1 or len({c.family for c in candidates}) == 1
    return kept_model, kept_report, Selection(tuple(results), kept, float(budget_s), forced)


def _score(result: CandidateResult) -> tuple[float, float]:
    """(multi-step, one-step) validation losses to rank by; a candidate whose loss could not be
    computed ranks last."""
    terms = (result.validation_multi_step, result.validation_one_step)
    if any(term is None or not math.isfinite(term) for term in terms):
        return (math.inf, math.inf)
    return terms
