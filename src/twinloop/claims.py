"""The paper's claims, each tested on paired per-seed differences (docs/RESULTS.md).

Runs of one seed share their vehicles, routes and task draws (common random numbers), so a method's statistic
minus the baseline's statistic of the same seed leaves out most of the variation between seeds. A claim is
judged on the mean of those differences over seeds and its 95 % Student-t interval:

* "lower" (the method's latency is lower than the baseline's): holds when the whole interval is below 0, does
  not hold when it is above 0, and otherwise cannot be told from these seeds;
* "similar" (the difference is marginal): holds when the whole interval lies within +-`margin` of the
  baseline's mean, does not hold when it lies entirely outside that band, and otherwise cannot be told.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from twinloop.report import ci95_half_width, latency_stats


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
    verdict: str  # holds | does not hold | cannot tell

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


def judge(stats: dict[tuple[str, int, str], dict[str, float]], claim: Claim) -> Verdict:
    """The claim against the seeds that have both the method and the baseline in its phase."""
    seeds = sorted({s for m, s, p in stats if m == claim.method and p == claim.phase} &
                   {s for m, s, p in stats if m == claim.baseline and p == claim.phase})
    base = np.array([stats[(claim.baseline, s, claim.phase)][claim.stat] for s in seeds])
    diff = np.array([stats[(claim.method, s, claim.phase)][claim.stat] for s in seeds]) - base
    mean, half = (float(diff.mean()), ci95_half_width(diff)) if seeds else (math.nan, math.nan)
    base_mean = float(base.mean()) if seeds else math.nan
    lo, hi = mean - half, mean + half
    if not math.isfinite(half):
        verdict = "cannot tell"
    elif claim.kind == "lower":
        verdict = "holds" if hi < 0 else "does not hold" if lo > 0 else "cannot tell"
    else:
        band = claim.margin * abs(base_mean)
        verdict = "holds" if -band < lo and hi < band else "does not hold" if lo > band or hi < -band else "cannot tell"
    return Verdict(claim, len(seeds), base_mean, mean, half, verdict)
