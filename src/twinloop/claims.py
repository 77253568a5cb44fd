"""The paper's claims, each tested on paired per-seed differences (docs/RESULTS.md).

Runs of one seed share their vehicles, routes and task draws (common random numbers), so a method's statistic
minus the baseline's statistic of the same seed leaves out most of the variation between seeds. A claim is
judged on the mean of those differences d over n seeds, with its 95 % Student-t interval d +- t * s / sqrt(n),
and a p-value of the paired t statistic on n - 1 degrees of freedom:

* "lower" (the method's latency is lower than the baseline's): p is the two-sided p of d = 0;
* "similar" (the difference is marginal, within +-band = +-`margin` x the baseline's mean): p is that of the
  two one-sided tests (TOST) of d <= -band and d >= +band, the larger of their two one-sided p-values.

The claims judged together (one grid's table) are one family: their p-values are adjusted by Holm-Bonferroni
(sorted ascending p_(1) <= ... <= p_(m), adjusted p_(i) = max over j <= i of min(1, (m - j + 1) p_(j))), so
that the chance of any wrong "holds" or "does not hold" in the table stays below 5 %. The verdicts:

* "holds": adjusted p < 0.05 ("lower": with d < 0);
* "does not hold": "lower", adjusted p < 0.05 with d > 0; "similar", the whole 95 % interval outside +-band;
* otherwise the seeds do not decide, and of those
  * "excludes the paper's effect" ("lower" claims only): the paper's own difference D (method minus baseline
    in its Table I, one unseeded run each) is on the claimed side (D < 0), and the whole 95 % interval lies
    above it (d - t * s / sqrt(n) > D): whatever the effect is, it is smaller than the one the paper reports;
  * "too noisy to tell": every other case (the interval reaches down to the paper's D, the paper has no such
    D, a "similar" claim's interval straddles an edge of the band, or one seed gives no interval).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twinloop.report import ci95_half_width, latency_stats, t_cdf

ALPHA = 0.05  # the family-wise error rate of one table's verdicts
HOLDS, FAILS = "holds", "does not hold"
EXCLUDES_PAPER, TOO_NOISY = "excludes the paper's effect", "too noisy to tell"


@dataclass(frozen=True)
class Claim:
    text: str  # what the paper says, in short
    method: str
    baseline: str
    phase: str  # a scenario phase name
    stat: str  # mean | p90 | p99
    kind: str = "lower"  # lower | similar
    margin: float = 0.10  # "similar": the band, as a fraction of the baseline's mean


@dataclass(frozen=True)
class Verdict:
    claim: Claim
    seeds: int
    baseline_mean: float  # the baseline's statistic, mean over seeds
    diff_mean: float  # method - baseline, mean over seeds
    diff_ci95: float  # half-width
    p: float  # raw p-value (module docstring); NaN below two seeds
    p_holm: float  # Holm-adjusted within the family judged together
    paper_diff: float  # the paper's Table I method - baseline; NaN where it has none
    verdict: str  # HOLDS | FAILS | EXCLUDES_PAPER | TOO_NOISY

    @property
    def relative(self) -> float:
        return self.diff_mean / self.baseline_mean if self.baseline_mean else math.nan


PAPER_CLAIMS = [
    Claim("DT (k=1) lowers the phase-1 mean against Online", "dt-k1", "online", "phase1", "mean"),
    Claim("DT (k=1) lowers the phase-2 mean against Online", "dt-k1", "online", "phase2", "mean"),
    Claim("DT (k=1) lowers the phase-2 P99 against Online", "dt-k1", "online", "phase2", "p99"),
    *[Claim(f"{name} is worse than Online in {p}", "online", method, p, "mean")
      for method, name in (("offline", "Offline"), ("offline-reference", "Offline (reference)"))
      for p in ("phase1", "phase2", "phase3")],
    *[Claim(f"Exploit with T_DT=500 is lower than with T_DT=250 in {p}", "exploit-500", "exploit-250", p, "mean")
      for p in ("phase1", "phase2")],
    Claim("k=2 lowers the phase-1 mean against k=1", "dt-k2", "dt-k1", "phase1", "mean"),
    *[Claim(f"k=4 regresses against k=2 in {p}", "dt-k2", "dt-k4", p, "mean") for p in ("phase1", "phase2", "phase3")],
    *[Claim(f"single- and multi-scenario differ marginally in {p} (within 10 %)", "dt-multi-k1", "dt-k1", p, "mean",
            kind="similar") for p in ("phase1", "phase2", "phase3")],
]


def per_seed_stats(tasks: dict[str, np.ndarray]) -> dict[tuple[str, int, str], dict[str, float]]:
    """(method, seed, phase name) -> n, mean, p90, p99 of that run's finite latencies in that phase."""
    (methods, m), (seeds, s), (phases, p) = (np.unique(np.asarray(tasks[c]), return_inverse=True)
                                             for c in ("method", "seed", "phase_name"))
    latency = np.asarray(tasks["latency_s"], dtype=np.float64)
    key = (m * len(seeds) + s) * len(phases) + p  # one integer per (method, seed, phase)
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    out = {}
    for k, lo, hi in zip(keys, starts, [*starts[1:], len(order)], strict=True):
        values = latency[order[lo:hi]]
        values = values[np.isfinite(values)]
        rest, pi = divmod(int(k), len(phases))
        mi, si = divmod(rest, len(seeds))
        out[(str(methods[mi]), int(seeds[si]), str(phases[pi]))] = {"n": int(values.size), **latency_stats(values)}
    return out


def holm(p_values: list[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the input order; a NaN p (no test) stays NaN, uncounted."""
    finite = sorted((p, i) for i, p in enumerate(p_values) if math.isfinite(p))
    adjusted = [math.nan] * len(p_values)
    running = 0.0  # adjusted p-values never decrease along the sorted order
    for rank, (p, i) in enumerate(finite):
        running = max(running, min(1.0, (len(finite) - rank) * p))
        adjusted[i] = running
    return adjusted


def _t_tail_above(mean: float, mu: float, sd: float, n: int) -> float:
    """One-sided p of the paired t test, P(T >= t) for t = (mean - mu) / (sd / sqrt(n)) on n - 1 dof."""
    num, se = mean - mu, sd / math.sqrt(n)
    t = num / se if se > 0 else math.copysign(math.inf, num) if num else 0.0  # identical differences
    return 1.0 - t_cdf(t, n - 1)


def p_value(diff: np.ndarray, claim: Claim, band: float) -> float:
    """The claim's raw p (module docstring): two-sided of d = 0 ("lower"), TOST against +-band ("similar")."""
    n = diff.size
    if n < 2:
        return math.nan
    mean, sd = float(diff.mean()), float(np.std(diff, ddof=1))
    if claim.kind == "lower":
        above = _t_tail_above(mean, 0.0, sd, n)
        return min(1.0, 2.0 * min(above, 1.0 - above))
    return max(_t_tail_above(mean, -band, sd, n), 1.0 - _t_tail_above(mean, band, sd, n))


def decide(claim: Claim, diff_mean: float, half: float, p_holm: float, band: float, paper_diff: float) -> str:
    """The verdict from the adjusted p and the raw 95 % interval (the rules of the module docstring)."""
    lo, hi = diff_mean - half, diff_mean + half
    if claim.kind == "lower":
        if p_holm < ALPHA:
            return HOLDS if diff_mean < 0 else FAILS
        return EXCLUDES_PAPER if paper_diff < 0 and lo > paper_diff else TOO_NOISY
    if p_holm < ALPHA:
        return HOLDS
    return FAILS if lo > band or hi < -band else TOO_NOISY


def judge_family(stats: dict[tuple[str, int, str], dict[str, float]], family: list[Claim],
                 paper_diffs: list[float] | None = None) -> list[Verdict]:
    """The claims of one table, Holm-adjusted together; `paper_diffs`: each one's paper difference, or NaN."""
    paper_diffs = paper_diffs or [math.nan] * len(family)
    paired = [_paired(stats, claim) for claim in family]
    base_means = [float(base.mean()) if base.size else math.nan for base, _ in paired]
    bands = [claim.margin * abs(b) for claim, b in zip(family, base_means, strict=True)]
    raw = [p_value(diff, claim, band) for claim, (_, diff), band in zip(family, paired, bands, strict=True)]
    verdicts = []
    for claim, (_, diff), base_mean, band, p, p_holm, paper in zip(family, paired, base_means, bands, raw,
                                                                    holm(raw), paper_diffs, strict=True):
        mean, half = (float(diff.mean()), ci95_half_width(diff)) if diff.size else (math.nan, math.nan)
        verdicts.append(Verdict(claim, int(diff.size), base_mean, mean, half, p, p_holm, paper,
                                decide(claim, mean, half, p_holm, band, paper)))
    return verdicts


def judge(stats: dict[tuple[str, int, str], dict[str, float]], claim: Claim,
          paper_diff: float = math.nan) -> Verdict:
    """One claim on its own (a family of one: the adjusted p is the raw one)."""
    return judge_family(stats, [claim], [paper_diff])[0]


def _paired(stats: dict[tuple[str, int, str], dict[str, float]],
            claim: Claim) -> tuple[np.ndarray, np.ndarray]:
    """The baseline's statistic and method - baseline, per seed that has both in the claim's phase."""
    seeds = sorted({s for m, s, p in stats if m == claim.method and p == claim.phase} &
                   {s for m, s, p in stats if m == claim.baseline and p == claim.phase})
    base = np.array([stats[(claim.baseline, s, claim.phase)][claim.stat] for s in seeds], dtype=np.float64)
    method = np.array([stats[(claim.method, s, claim.phase)][claim.stat] for s in seeds], dtype=np.float64)
    return base, method - base
