"""Accuracy on axes the project never simulated: the held-out sweep of issue 11.

The logs come from ``benchmarks/axis_sweep.py``, an independent generator (its own plant
integrator, controller, sensors and stock MCAP writer; written by a helper that did not write
the estimator). Each log is analysed as a user would, with only ``--km`` (and
``--offset-model const`` for linear axes), and both estimators are compared with the truth:
the replayed pipeline (``summary.json`` ``estimate``) and the batch reference (``batch``).
Harmonic cases (an unbalance at a phase, tau_v != 0) are analysed with
``--offset-model harmonic``.

    .venv/bin/python -m benchmarks.bench_accuracy [--n 60] [--first-seed 0] [--jobs 2]

Seeds below ``--tuning`` (default 20) are the ones the estimator was tuned on; the others are
held out and reported apart. Logs are cached in ``benchmarks/.cache/sweep/``. Errors: J, d,
tau_c relative to the truth, tau_u and tau_v relative to max(|tau_u|, |tau_v|, 0.3 tau_c)
(the unbalance's amplitude; tau_v = 0 but for harmonic cases, where this is max(|tau_u|,
0.3 tau_c) as the sweep scores). A case passes when J is within 5 % and d, tau_c, tau_u (and
tau_v for harmonic cases) within 10 %.

``--family mismatch`` scores the same way the logs of ``benchmarks/mismatch_sweep.py``: axes
of the sweep's distribution with torque the model lacks (low-order ripple, position-dependent,
Stribeck or asymmetric Coulomb friction, a current offset or lag, a compliant coupling), whose
truth is the physical parameter (that module's docstring). Its tuning block is seeds 0-39
(``--tuning`` defaults to 40 there), its held-out block 1000-1099:

    .venv/bin/python -m benchmarks.bench_accuracy --family mismatch --n 40
    .venv/bin/python -m benchmarks.bench_accuracy --family mismatch --first-seed 1000 --n 100

Beside the pass counts, both families report per block: parameters within target, bounds given
and containing the truth, withheld parameters (no bounds) and those of them with a warning
naming a confounder (a segment warning that starts with the parameter's name and contains
"confounded with"), and the median relative half-width of the bounds per parameter (tau_u's
relative to the amplitude the errors use). The mismatch family adds these per effect. Its logs
are cached in ``benchmarks/.cache/mismatch/`` under a name that changes with the case.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks import axis_sweep, mismatch_sweep

CACHE = Path(__file__).resolve().parent / ".cache" / "sweep"
MISMATCH_CACHE = CACHE.parent / "mismatch"
FAMILIES = ("sweep", "mismatch")
TUNING_DEFAULT = {"sweep": 20, "mismatch": 40}
Case = axis_sweep.AxisCase | mismatch_sweep.MismatchCase
PARAMS = ("J", "d", "tau_c", "tau_u")
HARMONIC_PARAMS = (*PARAMS, "tau_v")
LIMITS = {"J": 0.05, "d": 0.10, "tau_c": 0.10, "tau_u": 0.10, "tau_v": 0.10}


@dataclass(frozen=True)
class CaseResult:
    """One analysed case: errors of both estimators, bounds and their coverage."""

    seed: int
    label: str
    scored: bool
    replay_error: dict[str, float]
    batch_error: dict[str, float]
    bounds_given: dict[str, bool]
    bounds_contain: dict[str, bool]
    j_half_width: float
    divergences: int
    sample_time_error: float
    error: str = ""
    half_widths: dict[str, float] = dataclasses.field(default_factory=dict)
    warned: dict[str, bool] = dataclasses.field(default_factory=dict)
    effects: tuple[str, ...] = ()

    @property
    def params(self) -> tuple[str, ...]:
        """The parameters scored: with tau_v for a harmonic case."""
        return HARMONIC_PARAMS if "tau_v" in self.bounds_given else PARAMS

    def passed(self, which: str = "replay") -> bool:
        """J within 5 %, the others within 10 %."""
        errors = self.replay_error if which == "replay" else self.batch_error
        return bool(errors) and all(abs(errors.get(k, math.inf)) <= LIMITS[k] for k in self.params)

    def within(self) -> int:
        """Number of parameters whose replay error is within its limit (LIMITS)."""
        return sum(abs(self.replay_error.get(k, math.inf)) <= LIMITS[k] for k in self.params)

    @property
    def withheld(self) -> list[str]:
        """Parameters the tool gave no bounds for."""
        return [k for k, given in self.bounds_given.items() if not given]

    @property
    def missed(self) -> list[str]:
        """Parameters whose bounds were given and do not contain the truth."""
        return [k for k, inside in self.bounds_contain.items() if not inside]


def relative_errors(estimate: dict[str, float], truth: dict[str, float]) -> dict[str, float]:
    """Errors as the sweep scores them (tau_u, and tau_v where ``estimate`` has it, against
    max(|tau_u|, |tau_v|, 0.3 tau_c))."""
    out = {}
    amplitude = max(abs(truth["tau_u"]), abs(truth.get("tau_v", 0.0)), 0.3 * abs(truth["tau_c"]))
    for k in HARMONIC_PARAMS if "tau_v" in estimate else PARAMS:
        scale = amplitude if k in ("tau_u", "tau_v") else abs(truth[k])
        out[k] = (estimate[k] - truth[k]) / scale
    return out


def confounder_warned(name: str, warnings: list[str]) -> bool:
    """Whether a warning starts with the parameter's name and says "confounded with"."""
    for w in warnings:
        rest = w[len(name) :]
        starts = w.startswith(name) and not (rest[:1].isalnum() or rest[:1] == "_")
        if starts and "confounded with" in w:
            return True
    return False


def log_for(case: Case) -> Path:
    """The case's log, written once into the cache."""
    if isinstance(case, mismatch_sweep.MismatchCase):
        MISMATCH_CACHE.mkdir(parents=True, exist_ok=True)
        key = json.dumps(case.to_json(), sort_keys=True, default=str).encode()
        digest = hashlib.sha256(key).hexdigest()[:10]
        path = MISMATCH_CACHE / f"mismatch-{case.seed:04d}-{digest}.mcap"
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            mismatch_sweep.write_mcap(case, tmp)
            tmp.replace(path)
        return path
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"axis-{case.seed:04d}.mcap"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        axis_sweep.write_mcap(case, tmp)
        tmp.replace(path)
    return path


def analyse(item: Case) -> CaseResult:
    """Analyse one case's log with only km (and the offset model) given."""
    from camplat_ident.errors import CamplatError
    from camplat_ident.model import OffsetModel
    from camplat_ident.pipeline import AnalyzeOptions, analyze_logs

    truth = item.truth()
    effects: tuple[str, ...] = ()
    if isinstance(item, mismatch_sweep.MismatchCase):
        case, effects = item.base, tuple(item.effects())
    else:
        case = item
    label = f"{case.kind} J={truth['J']:.3g} {case.rate_hz:g}Hz {case.profile}"
    scored = True
    offset = {"const": OffsetModel.CONST, "harmonic": OffsetModel.HARMONIC}.get(
        case.offset_model, OffsetModel.COS
    )
    try:
        result = analyze_logs([log_for(item)], AnalyzeOptions(km=case.km, offset_model=offset))
    except CamplatError as err:
        return CaseResult(
            item.seed, label, scored, {}, {}, {}, {}, math.nan, 0, math.nan, str(err),
            effects=effects,
        )  # fmt: skip
    seg = max(result.segments, key=lambda s: s.time_s.size)
    replay_err = relative_errors(seg.estimate, truth)
    batch_err = relative_errors(seg.batch.summary()["estimate"], truth) if seg.batch else {}  # type: ignore[arg-type]
    names = seg.offset_model.names
    given = {k: seg.bounds[k] is not None for k in names}
    contain = {k: bool(b[0] <= truth[k] <= b[1]) for k in names if (b := seg.bounds[k]) is not None}
    jb = seg.bounds["J"]
    half = (jb[1] - jb[0]) / 2 / truth["J"] if jb else math.nan
    amplitude = max(abs(truth["tau_u"]), abs(truth.get("tau_v", 0.0)), 0.3 * abs(truth["tau_c"]))
    half_widths = {}
    for k in names:
        b = seg.bounds[k]
        scale = amplitude if k in ("tau_u", "tau_v") else abs(truth[k])
        half_widths[k] = (b[1] - b[0]) / 2 / scale if b is not None else math.nan
    warned = {k: confounder_warned(k, list(seg.warnings)) for k in names if not given[k]}
    return CaseResult(
        item.seed,
        label,
        scored,
        replay_err,
        batch_err,
        given,
        contain,
        half,
        int(seg.replay.counters.n_divergences),
        result.sample_time_s * case.rate_hz - 1.0,
        half_widths=half_widths,
        warned=warned,
        effects=effects,
    )


def _fmt(errors: dict[str, float]) -> str:
    if not errors:
        return " ".join(f"{'-':>7}" for _ in PARAMS)
    return " ".join(f"{100 * errors[k]:+6.1f}%" for k in PARAMS)


def report(results: list[CaseResult], tuning: int) -> dict[str, Any]:
    """Print the per-case table and the pass counts; return the counts."""
    print(
        f"{'seed':>4} {'case':<34} {'replay J, d, tau_c, tau_u':<33} "
        f"{'batch J, d, tau_c, tau_u':<33} bounds  J+-   T err"
    )
    for r in results:
        n_given = sum(r.bounds_given.values())
        n_in = sum(r.bounds_contain.values())
        flag = "" if r.scored else "  (not scored)"
        if "tau_v" in r.replay_error or "tau_v" in r.batch_error:
            flag += "  harmonic tau_v: replay " + " batch ".join(
                f"{100 * e['tau_v']:+.1f}%" if "tau_v" in e else "-"
                for e in (r.replay_error, r.batch_error)
            )
        if r.error:
            print(f"{r.seed:>4} {r.label:<34} error: {r.error}")
            continue
        print(
            f"{r.seed:>4} {r.label:<34} {_fmt(r.replay_error)} {_fmt(r.batch_error)} "
            f"{n_in}/{n_given}/{len(r.params)} {100 * r.j_half_width:4.1f}% "
            f"{100 * r.sample_time_error:+.3f}%"
            f"{' DIVERGED' if r.divergences else ''}{flag}{_extra_columns(r)}"
        )
    counts: dict[str, Any] = {}
    for name, group in (
        ("tuning", [r for r in results if r.seed < tuning]),
        ("held-out", [r for r in results if r.seed >= tuning]),
        ("all", results),
    ):
        scored = [r for r in group if r.scored and not r.error]
        if not scored:
            continue
        given = sum(sum(r.bounds_given.values()) for r in scored)
        inside = sum(sum(r.bounds_contain.values()) for r in scored)
        widths = [r.j_half_width for r in scored if math.isfinite(r.j_half_width)]
        row = {
            "cases": len(scored),
            "replay_pass": sum(r.passed("replay") for r in scored),
            "batch_pass": sum(r.passed("batch") for r in scored),
            "bounds_given": given,
            "bounds_of": sum(len(r.params) for r in scored),
            "bounds_contain": inside,
            "median_J_half_width": statistics.median(widths) if widths else math.nan,
            "divergences": sum(r.divergences for r in scored),
            "errors": sum(1 for r in group if r.error),
            **_bounds_summary(scored),
        }
        counts[name] = row
        print(
            f"{name:>8}: {row['cases']} cases; within J 5 % / others 10 %: replay "
            f"{row['replay_pass']}, batch {row['batch_pass']}; bounds given {given} of "
            f"{row['bounds_of']} ({100 * given / row['bounds_of']:.0f} %), containing the truth "
            f"{inside} ({100 * inside / max(given, 1):.0f} %); median J half-width "
            f"{100 * row['median_J_half_width']:.1f} %; divergences {row['divergences']}"
        )
        halves = ", ".join(
            f"{k} {100 * row['median_half_width'][k]:.1f} %" for k in row["median_half_width"]
        )
        print(
            f"{'':>8}  parameters within target {row['params_within']} of {row['bounds_of']}; "
            f"withheld {row['withheld']}, of them warned of a confounder {row['withheld_warned']}"
            f"; bounds missing the truth {row['bounds_missed']}; median half-width {halves}"
        )
        if any(r.effects for r in scored):
            row["per_effect"] = _effect_table(scored)
    return counts


def _extra_columns(r: CaseResult) -> str:
    """The per-case columns beside the sweep's: withheld (w: warned), missed, effects."""
    out = ""
    if r.withheld:
        out += "  withheld " + ",".join(k + ("(w)" if r.warned.get(k) else "") for k in r.withheld)
    if r.missed:
        out += "  MISSED " + ",".join(r.missed)
    if r.effects:
        out += "  [" + " ".join(r.effects) + "]"
    return out


def _median(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return statistics.median(finite) if finite else math.nan


def _bounds_summary(scored: list[CaseResult]) -> dict[str, Any]:
    """Parameters within target, withheld (and warned), missed, median half-width per param."""
    return {
        "params_within": sum(r.within() for r in scored),
        "withheld": sum(len(r.withheld) for r in scored),
        "withheld_warned": sum(sum(r.warned.values()) for r in scored),
        "bounds_missed": sum(len(r.missed) for r in scored),
        "median_half_width": {
            k: _median([r.half_widths.get(k, math.nan) for r in scored]) for k in PARAMS
        },
    }


def _effect_table(scored: list[CaseResult]) -> dict[str, Any]:
    """Per effect (cases having it, possibly among others): the bounds' counts and which
    parameters' bounds missed the truth; printed as a table."""
    table: dict[str, Any] = {}
    print(
        f"{'':>8}  {'effect':<20} cases  within  given  contain  missed  withheld(warned)  "
        "missed per parameter"
    )
    for effect in mismatch_sweep.EFFECTS:
        group = [r for r in scored if effect in r.effects]
        if not group:
            continue
        per_param = {k: sum(k in r.missed for r in group) for k in HARMONIC_PARAMS}
        row = {
            "cases": len(group),
            "alone": sum(r.effects == (effect,) for r in group),
            "params_within": sum(r.within() for r in group),
            "params": sum(len(r.params) for r in group),
            "bounds_given": sum(sum(r.bounds_given.values()) for r in group),
            "bounds_contain": sum(sum(r.bounds_contain.values()) for r in group),
            "bounds_missed": sum(len(r.missed) for r in group),
            "withheld": sum(len(r.withheld) for r in group),
            "withheld_warned": sum(sum(r.warned.values()) for r in group),
            "missed_per_param": per_param,
        }
        table[effect] = row
        missed = ", ".join(f"{k} {n}" for k, n in per_param.items() if n) or "-"
        print(
            f"{'':>8}  {effect:<20} {row['cases']:>5}  {row['params_within']:>3}/{row['params']:<3}"
            f" {row['bounds_given']:>5}  {row['bounds_contain']:>7}  {row['bounds_missed']:>6}  "
            f"{row['withheld']:>8}({row['withheld_warned']})        {missed}"
        )
    return table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", choices=FAMILIES, default="sweep", help="default sweep")
    parser.add_argument("--n", type=int, default=60, help="number of cases (default 60)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument(
        "--tuning", type=int, help="seeds below are tuning cases (sweep 20, mismatch 40)"
    )
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    if args.tuning is None:
        args.tuning = TUNING_DEFAULT[args.family]
    draw = mismatch_sweep.draw_case if args.family == "mismatch" else axis_sweep.draw_case
    cases: list[Case] = [draw(s) for s in range(args.first_seed, args.first_seed + args.n)]
    for case in cases:  # write the logs first, in this process (the generator compiles once)
        log_for(case)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(analyse, cases))
    counts = report(results, args.tuning)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "family": args.family,
                    "counts": counts,
                    "cases": [{**r.__dict__, "within": r.within()} for r in results],
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
