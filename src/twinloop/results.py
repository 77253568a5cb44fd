"""The kept results: compact per-task files under results/, and docs/RESULTS.md regenerated from them alone.

`twinloop keep RUN_DIR [RUN_DIR ...] results/NAME` packs one grid, run as one or several experiments (other
seeds in each), into `results/NAME/`: per run (method, seed) the tick of each task (uint16), its phase (uint8)
and its latency (float32, the tables' and figures' only input), compressed, one file per seed; and the metadata of every
experiment (command, commit, versions, seeds, the resolved scenario).
`twinloop report results/ --out docs/RESULTS.md` rebuilds every table and figure from those folders, in
seconds, and appends `results/NOTES.md` (the discussion, written by hand) verbatim.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twinloop import claims, detector, report
from twinloop.errors import InputError
from twinloop.latency import latency_stats
from twinloop.methods import BASELINES, parse_method
from twinloop.scenario import parse_scenario

TASKS_FILE = "seed{seed}.tasks.npz"  # one per seed: each stays small (~1.1 MB for the 11-row grid)
META_FILE = "run.json"
NOTES_FILE = "NOTES.md"


class ResultsError(InputError):
    """A results folder that is missing a file or does not hold what it should; nothing was written."""


SCENARIO_ORDER = {"reference": 0, "paper": 1}  # the report's order of grids
TABLE_I_PHASES = ["warmup", "phase1", "phase2", "phase3"]  # the paper's values are shown next to these only
DETECTION_HORIZON_WINDOWS = 3  # a detection explains a change at most this many detector windows before it
REFERENCE_TRACES = {"online": "online.csv", "dt-k1": "1_500.csv"}  # the reference's own runs (one each)
PAPER_ROW = {"offline-reference": "Offline"}  # methods compared with a paper row of another label


GRID_KEYS = ("scenario", "engine", "time_scale", "methods", "resolved_scenario")  # what makes experiments one grid


def keep(run_dirs: list[Path], dest: Path, add: bool = False, against: Path | None = None) -> dict:
    """Pack finished experiments (each a tasks.csv + run.json) into `dest` as one: the same scenario, engine, time
    scale and methods, each seed from one of them (several invocations of one grid, on one machine or many).
    `add`: `dest` already holds kept seeds of this grid and the new ones join them. `against`: another kept folder
    of the same scenario, engine and time scale (an ablation's or an extra method's baseline grid), recorded by its
    name so the report pairs this folder's runs with that one's, seed by seed.
    Returns the kept metadata; nothing is written unless every folder fits."""
    run_dirs, dest = [Path(d) for d in run_dirs], Path(dest)
    metas, tables = [], []
    for run_dir in run_dirs:
        for name in ("tasks.csv", "run.json"):
            if not (run_dir / name).is_file():
                raise ResultsError(f"{run_dir} has no {name}: not a finished experiment")
        metas.append(json.loads((run_dir / "run.json").read_text()))
        tables.append(report.read_tasks_csv(run_dir / "tasks.csv"))
    if not metas:
        raise ResultsError("keep needs at least one experiment folder")
    previous = _previous(dest, add)
    first, first_dir = (previous, dest) if previous else (metas[0], run_dirs[0])
    for meta, run_dir in zip(metas, run_dirs, strict=True):
        for key in GRID_KEYS:
            if _grid_value(meta, key) != _grid_value(first, key):
                raise ResultsError(f"{run_dir}: its {key} differs from {first_dir}'s: not one grid")
    old_seeds = previous["seeds"] if previous else []
    seeds = [*old_seeds, *(s for meta in metas for s in meta["seeds"])]
    if len(set(seeds)) != len(seeds):
        raise ResultsError(f"a seed is in more than one folder: {sorted(seeds)}")
    against_name = _against(first, against, previous)
    step = parse_scenario(first["resolved_scenario"]).step_s
    arrays: dict[int, dict[str, np.ndarray]] = {}  # seed -> that seed's runs
    runs = []
    for tasks in tables:
        for method in dict.fromkeys(tasks["method"].tolist()):
            for seed in sorted(set(tasks["seed"][tasks["method"] == method].tolist())):
                sel = (tasks["method"] == method) & (tasks["seed"] == seed)
                run = arrays.setdefault(int(seed), {})
                run[f"{method}/tick"] = np.rint(tasks["sim_time"][sel] / step).astype(np.uint16)
                run[f"{method}/phase"] = tasks["phase"][sel].astype(np.uint8)
                run[f"{method}/latency_s"] = tasks["latency_s"][sel].astype(np.float32)
                runs.append({"method": method, "seed": int(seed)})
    sources = [{"folder": str(d), "command": m["command"], "commit": m.get("commit", "unknown"),
                "seeds": m["seeds"], "versions": m["versions"]} for d, m in zip(run_dirs, metas, strict=True)]
    base = previous or {k: v for k, v in metas[0].items() if k not in ("runs", "command")}
    kept = {**base, "seeds": sorted(seeds),
            "wall_s_total": (previous["wall_s_total"] if previous else 0.0) + sum(m["wall_s_total"] for m in metas),
            "runs": [*(previous["runs"] if previous else []), *(r for m in metas for r in m["runs"])],
            "kept": {"from": [*(previous["kept"]["from"] if previous else []), *sources],
                     "runs": [*(previous["kept"]["runs"] if previous else []), *runs], "step_s": step,
                     "phase_names": [p["name"] for p in first["resolved_scenario"]["phases"]],
                     **({"against": against_name} if against_name else {})}}
    dest.mkdir(parents=True, exist_ok=True)
    for seed, seed_arrays in arrays.items():
        np.savez_compressed(dest / TASKS_FILE.format(seed=seed), **seed_arrays)
    (dest / META_FILE).write_text(json.dumps(kept, indent=1))
    return kept


def _grid_value(meta: dict, key: str):
    """A grid key as compared: the scenario as this version reads it, and the methods by name (what defines a
    method), so a field added since (at its default, which keeps the old behaviour) does not split one grid."""
    if key == "resolved_scenario":
        return parse_scenario(meta[key])
    if key == "methods":
        return [m["name"] for m in meta[key]]
    return meta[key]


def _previous(dest: Path, add: bool) -> dict | None:
    """What `dest` already keeps (with `add`), checked; None for a new folder."""
    exists = (dest / META_FILE).is_file()
    if exists and not add:
        raise ResultsError(f"{dest} already keeps a grid: pass --add to add seeds to it, or keep into a new folder")
    if not exists:
        if add:
            raise ResultsError(f"{dest} keeps nothing yet: --add adds seeds to a kept grid")
        if dest.exists() and any(dest.glob("*.tasks.npz")):
            raise ResultsError(f"{dest} holds kept tasks without its {META_FILE}: remove them first")
        return None
    load(dest)  # every seed file it names is there
    return json.loads((dest / META_FILE).read_text())


def _against(meta: dict, against: Path | None, previous: dict | None) -> str | None:
    """The baseline folder's name, checked against `meta`'s grid; an added grid keeps the one it had."""
    had = previous["kept"].get("against") if previous else None
    if against is None:
        return had
    against = Path(against)
    if had is not None and had != against.name:
        raise ResultsError(f"this grid is kept against {had}, not {against.name}")
    _, base = load(against)
    for key in ("scenario", "time_scale"):  # another engine: the report compares the two task by task
        if base[key] != meta[key]:
            raise ResultsError(f"{against}: its {key} {base[key]!r} is not this grid's {meta[key]!r}")
    return against.name


def load(folder: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The kept tasks of `folder` as columns (method, seed, sim_time, latency_s, phase, phase_name) and its metadata."""
    folder = Path(folder)
    if not (folder / META_FILE).is_file():
        raise ResultsError(f"{folder} has no {META_FILE}: keep an experiment there first (twinloop keep)")
    meta = json.loads((folder / META_FILE).read_text())
    kept = meta.get("kept")
    missing = sorted({TASKS_FILE.format(seed=r["seed"]) for r in kept["runs"]} - {p.name for p in folder.iterdir()}) \
        if kept else ["its *.tasks.npz"]
    if missing:
        raise ResultsError(f"{folder} has no {', '.join(missing)}: keep an experiment there first (twinloop keep)")
    names = np.array(kept["phase_names"])
    cols: dict[str, list[np.ndarray]] = {c: [] for c in ("method", "seed", "sim_time", "latency_s", "phase")}
    files = {seed: np.load(folder / TASKS_FILE.format(seed=seed)) for seed in {r["seed"] for r in kept["runs"]}}
    try:
        for run in kept["runs"]:  # in the order kept
            data, m = files[run["seed"]], run["method"]
            latency = data[f"{m}/latency_s"].astype(np.float64)
            cols["method"].append(np.full(latency.size, m))
            cols["seed"].append(np.full(latency.size, run["seed"], dtype=np.int64))
            cols["sim_time"].append(data[f"{m}/tick"].astype(np.float64) * kept["step_s"])
            cols["latency_s"].append(latency)
            cols["phase"].append(data[f"{m}/phase"].astype(np.int64))
    finally:
        for data in files.values():
            data.close()
    out = {c: np.concatenate(v) if v else np.zeros(0) for c, v in cols.items()}
    out["phase_name"] = names[out["phase"]] if out["phase"].size else np.zeros(0, dtype=str)
    return out, meta


# ---- docs/RESULTS.md ------------------------------------------------------------------------------------
PI_MARK = "†"  # a paper cell outside the 95 % prediction interval of one of our runs


def _seed_values(stats: dict, method: str, phase: str, stat: str, seeds: list[int]) -> np.ndarray:
    return np.array([stats[(method, s, phase)][stat] for s in seeds if (method, s, phase) in stats])


def _paper_value(paper: dict[str, list[float]] | None, labels: dict[str, str], method: str, phase: str,
                 stat: str) -> float:
    """The paper's Table I cell of `method` (by its label, or PAPER_ROW's row), NaN where it has none."""
    row = paper.get(PAPER_ROW.get(method, labels.get(method, method))) if paper else None
    if row is None or phase not in TABLE_I_PHASES:
        return math.nan
    return row[3 * TABLE_I_PHASES.index(phase) + report.STATS.index(stat)]


def _outside_pi(values: np.ndarray, ref: float) -> bool | None:
    """Whether `ref` lies outside the 95 % prediction interval for one more run (report.pi95_half_width) of
    the per-seed `values`; None where there is no interval (fewer than two seeds) or no `ref`."""
    half = report.pi95_half_width(values)
    if not (math.isfinite(half) and math.isfinite(ref)):
        return None
    return abs(ref - float(values.mean())) > half


def table_lines(stats: dict, methods: list[str], phases: list[str], labels: dict[str, str],
                paper: dict[str, list[float]] | None) -> list[str]:
    """Table I as markdown: each cell the mean over seeds of the per-seed statistic +- its 95 % half-width, with
    the paper's value in brackets, marked PI_MARK where it lies outside the 95 % prediction interval of one of
    our runs; then how many paper cells lie inside it, and the tasks per phase (mean over seeds)."""
    seeds = sorted({s for _, s, _ in stats})
    head = ["Method", *[f"{p} {s}" for p in phases for s in ("mean", "P90", "P99")]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    inside: dict[str, list[bool]] = {}  # method -> per paper cell with an interval, whether it is inside
    for method in methods:
        cells = []
        for phase in phases:
            for stat in report.STATS:
                values = _seed_values(stats, method, phase, stat, seeds)
                mean = float(values.mean()) if values.size else math.nan
                half = report.ci95_half_width(values)
                text = "-" if not math.isfinite(mean) else f"{mean:.2f}" + (f" ± {half:.2f}" if math.isfinite(half) else "")
                ref = _paper_value(paper, labels, method, phase, stat)
                outside = _outside_pi(values, ref)
                if outside is not None:
                    inside.setdefault(method, []).append(not outside)
                mark = PI_MARK if outside else ""
                cells.append(text + (f" ({ref:.2f}{mark})" if math.isfinite(ref) else ""))
        lines.append("| " + " | ".join([labels.get(method, method), *cells]) + " |")
    if inside:
        lines += ["", _pi_coverage_line(inside, labels, len(seeds))]
    lines += ["", "Tasks per phase (mean over seeds): " + ", ".join(
        f"{p} {np.mean([stats[(methods[0], s, p)]['n'] for s in seeds if (methods[0], s, p) in stats]):.0f}"
        for p in phases) + "."]
    return lines


def _pi_coverage_line(inside: dict[str, list[bool]], labels: dict[str, str], seeds: int) -> str:
    """How many of the paper's cells lie inside the 95 % prediction interval of one of our runs: over Table
    I's own rows, per row, and apart for the rows compared with a paper row of another label (PAPER_ROW)."""
    own = [m for m in inside if m not in PAPER_ROW]
    counts = [f"**{sum(sum(inside[m]) for m in own)} of {sum(len(inside[m]) for m in own)}** ("
              + ", ".join(f"{labels.get(m, m)} {sum(inside[m])}/{len(inside[m])}" for m in own) + ")"] if own else []
    counts += [f"{labels.get(m, m)} against the paper's {PAPER_ROW[m]} row: {sum(inside[m])} of {len(inside[m])}"
               for m in inside if m in PAPER_ROW]
    return (f"Paper cells inside the 95 % prediction interval of one run from these {seeds} seeds "
            f"(mean ± t · s · √(1 + 1/n); {PI_MARK}: outside): " + "; ".join(counts) + ".")


def _fmt_p(p: float) -> str:
    return "-" if not math.isfinite(p) else "< 0.001" if p < 0.001 else f"{p:.3f}"


def claim_lines(stats: dict, labels: dict[str, str], paper: dict[str, list[float]] | None) -> list[str]:
    """The paper's claims that this grid can judge, as one Holm family (claims.judge_family), one row each."""
    lines = ["| claim | seeds | baseline | difference (95 % CI) | relative | the paper's difference | p | "
             "Holm p | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    present = {(m, p) for m, _, p in stats}
    family = [c for c in claims.PAPER_CLAIMS if {(c.method, c.phase), (c.baseline, c.phase)} <= present]
    paper_diffs = [_paper_value(paper, labels, c.method, c.phase, c.stat)
                   - _paper_value(paper, labels, c.baseline, c.phase, c.stat) for c in family]
    for c, v in zip(family, claims.judge_family(stats, family, paper_diffs), strict=True):
        lines.append(f"| {c.text} ({c.stat}; {c.method} - {c.baseline}) | {v.seeds} | {v.baseline_mean:.2f} s | "
                     f"{v.diff_mean:+.2f} ± {v.diff_ci95:.2f} s | {100 * v.relative:+.1f} % | "
                     + (f"{v.paper_diff:+.2f} s" if math.isfinite(v.paper_diff) else "-")
                     + f" | {_fmt_p(v.p)} | {_fmt_p(v.p_holm)} | **{v.verdict}** |")
    return [line.replace("± nan s", "s (one seed: no interval)") for line in lines]


def _vs(stats_a: dict, method_a: str, stats_b: dict, method_b: str, phase: str, stat: str) -> claims.Verdict:
    """`method_a` of one grid against `method_b` of the same or another grid, paired by seed."""
    both = {("a", s, p): v for (m, s, p), v in stats_a.items() if m == method_a}
    both |= {("b", s, p): v for (m, s, p), v in stats_b.items() if m == method_b}
    return claims.judge(both, claims.Claim("", "a", "b", phase, stat))


def paired_lines(pairs: list[tuple[str, dict, str, dict, str]], phases: list[str]) -> list[str]:
    """One row per (text, stats, method, baseline stats, baseline): the paired per-seed difference of the mean and
    the P99 in each phase, ± its 95 % half-width, relative to the baseline; **lower** / **higher** where the
    interval excludes 0."""
    head = ["comparison", "seeds", *[f"{p} {s}" for p in phases for s in ("mean", "P99")]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for text, stats_a, method_a, stats_b, method_b in pairs:
        cells, seeds = [], 0
        for phase in phases:
            for stat in ("mean", "p99"):
                v = _vs(stats_a, method_a, stats_b, method_b, phase, stat)
                seeds = max(seeds, v.seeds)
                word = {"holds": " **lower**", "does not hold": " **higher**"}.get(v.verdict, "")
                cells.append("-" if not v.seeds else f"{v.diff_mean:+.2f} ± {v.diff_ci95:.2f} "
                             f"({100 * v.relative:+.0f} %){word}".replace("± nan ", ""))
        lines.append("| " + " | ".join([text, str(seeds), *cells]) + " |")
    return lines


def identity_lines(tasks: dict[str, np.ndarray], other: dict[str, np.ndarray], labels: dict[str, str]) -> list[str]:
    """Per run (method, seed) in both: whether every tick holds the same tasks with the same latencies (the kept
    float32 values, each tick's sorted: the kept files have no vehicle ids) and the largest latency difference."""
    lines = ["| method | seed | tasks (here / there) | identical | largest latency difference (s) |",
             "|---|---|---|---|---|"]
    for method in dict.fromkeys(tasks["method"].tolist()):
        for seed in sorted(set(tasks["seed"][tasks["method"] == method].tolist())):
            a, b = (_run_tasks(t, method, seed) for t in (tasks, other))
            if b is None:
                continue
            same = np.array_equal(a, b, equal_nan=True)  # a lost task's NaN latency matches only another NaN
            gap = float(np.nanmax(np.abs(a[:, 2] - b[:, 2]), initial=0.0)) if a.shape == b.shape else math.nan
            lines.append(f"| {labels.get(method, method)} | {seed} | {len(a)} / {len(b)} | "
                         f"{'**yes**' if same else '**no**'} | {gap:.3g} |")
    return lines


def _run_tasks(tasks: dict[str, np.ndarray], method: str, seed: int) -> np.ndarray | None:
    """(tick, phase, latency) of one run, ordered by tick then latency; None when the run is not there."""
    sel = (tasks["method"] == method) & (tasks["seed"] == seed)
    if not sel.any():
        return None
    rows = np.column_stack([tasks["sim_time"][sel], tasks["phase"][sel], tasks["latency_s"][sel]])
    return rows[np.lexsort((rows[:, 2], rows[:, 0]))]


CREDIT_RULES = {"any feature": False, "feature matched": True}  # judge_detections' match_features per rule


@dataclass
class _Credited:
    """One crediting rule over every run of a detecting method: per kind of change, each change's delay (None:
    missed) and a random detector's chance of finding it; the detections credited to no change."""

    delays: dict[str, list[float | None]] = field(default_factory=dict)
    chances: dict[str, list[float]] = field(default_factory=dict)
    false_alarms: list[float] = field(default_factory=list)


def _credit(runs: list[tuple[list[detector.Change], list[tuple[float, str]]]], horizon_s: float, duration_s: float,
            match_features: bool) -> _Credited:
    """Every run's detections (time, feature) judged against its true changes under one rule, and a random
    detector with that run's alarms (features kept, times uniform over the run) under the same rule."""
    out = _Credited()
    for changes, detections in runs:
        judged = detector.judge_detections(changes, detections, horizon_s, match_features)
        chances = detector.random_detection_chances(changes, [f for _, f in detections], duration_s, horizon_s,
                                                    match_features)
        for change in changes:
            out.delays.setdefault(change.kind, []).append(judged.delays[change])
            out.chances.setdefault(change.kind, []).append(chances[change])
        out.false_alarms += judged.false_alarms
    return out


def _rate(found: int, total: int) -> str:
    return f"{found} ({100 * found / total:.0f} %)" if total else "-"


def _delay_cells(values: list[float | None]) -> tuple[str, str]:
    """Median and mean ± 95 % half-width of the delays of the changes found."""
    found = np.array([d for d in values if d is not None])
    if not found.size:
        return "-", "-"
    return f"{np.median(found):.1f}", f"{found.mean():.1f} ± {report.ci95_half_width(found):.1f}".replace("± nan", "(one)")


def detection_lines(meta: dict, method: str, figure: Path) -> list[str]:
    """How the change detector of `method` did on each seed against what really changed (phase starts, outage
    starts and ends), credited two ways (any feature; only a feature the change moves): detection rate against a
    random detector's with the same alarms, delay per kind of change, false alarms, the features that fired; and a
    figure of the feature-matched delays."""
    sc = parse_scenario(meta["resolved_scenario"])
    horizon = DETECTION_HORIZON_WINDOWS * sc.detector.window_s
    runs = [(detector.true_changes(sc, run["seed"]),
             [(e["time_s"], e["feature"]) for e in run["events"] if e["kind"] == "detected"])
            for run in meta["runs"] if run["method"] == method]
    rules = {rule: _credit(runs, horizon, sc.duration_s, match) for rule, match in CREDIT_RULES.items()}
    moved = "; ".join(f"at {c.t:g} s {', '.join(sorted(c.features))}" for c in runs[0][0] if c.kind == "phase change") \
        if runs else ""
    lines = [f"A detection explains the latest change at most {horizon:g} s ({DETECTION_HORIZON_WINDOWS} windows of "
             f"{sc.detector.window_s:g} s) before it; any other detection is a false alarm. {len(runs)} runs. "
             "*Any feature*: whatever feature fired. *Feature matched*: only a feature the change moves (an outage's "
             "start or end: capacity; a phase change: each feature whose expected value its definition changes, "
             f"never latency; here {moved or 'none'}). *Random*: the expected rate of a random detector with each "
             f"run's own alarms ({np.mean([len(d) for _, d in runs]) if runs else 0:.1f} per run, features kept) at "
             f"uniform random times over the run's {sc.duration_s:g} s, judged by the same rule; exact, not sampled "
             "(per change 1 - Π over the alarms of (1 - its credit span / the run's length)).", "",
             "| change | changes | detected, any feature | random, any feature | detected, feature matched | "
             "random, feature matched | delay median, any / matched (s) | delay mean ± 95 % CI, matched (s) |",
             "|---|---|---|---|---|---|---|---|"]
    kinds = list(rules["any feature"].delays)
    lines += [_detection_row(kind, [kind] if kind != "all" else kinds, rules)
              for kind in ([*kinds, "all"] if len(kinds) > 1 else kinds)]
    features: dict[str, int] = {}
    for _, detections in runs:
        for _, f in detections:
            features[f] = features.get(f, 0) + 1
    false_alarms = rules["any feature"].false_alarms
    lines += ["", f"False alarms: {len(false_alarms)} in {len(runs)} runs ({len(false_alarms) / max(len(runs), 1):.1f} "
              "per run)" + (f", at {', '.join(f'{t:g}' for t in sorted(false_alarms)[:12])}"
                            + (" ..." if len(false_alarms) > 12 else "") + " s" if false_alarms else "")
              + f"; feature matched {len(rules['feature matched'].false_alarms)}. Features that fired: "
              + (", ".join(f"{f} {n}" for f, n in sorted(features.items())) or "none") + "."]
    _plot_delays(rules["feature matched"].delays, figure)
    return lines


def _detection_row(name: str, kinds: list[str], rules: dict[str, _Credited]) -> str:
    """The table row of the changes of `kinds` (one kind, or every kind: the row `all`) under both rules."""
    delays = {r: [d for k in kinds for d in c.delays[k]] for r, c in rules.items()}
    random = {r: f"{100 * np.mean(v):.0f} %" for r, c in rules.items() if (v := [x for k in kinds for x in c.chances[k]])}
    n = len(delays["any feature"])
    found = {r: _rate(sum(d is not None for d in v), n) for r, v in delays.items()}
    (any_median, _), (matched_median, matched_mean) = (_delay_cells(delays[r]) for r in CREDIT_RULES)
    return (f"| {name} | {n} | {found['any feature']} | {random.get('any feature', '-')} | "
            f"{found['feature matched']} | {random.get('feature matched', '-')} | {any_median} / {matched_median} | "
            f"{matched_mean} |")


def _plot_delays(delays: dict[str, list[float | None]], figure: Path) -> None:
    """The delays of the changes found, one row per kind of change."""
    fig = report.new_figure(6.0, 3.5)
    ax = fig.add_subplot()
    for i, values in enumerate(delays.values()):
        found = [d for d in values if d is not None]
        ax.scatter(found, np.full(len(found), i) + np.linspace(-0.2, 0.2, len(found)), s=12, color=f"C{i}")
    ax.set_yticks(range(len(delays)), list(delays))
    ax.set_xlabel("detection delay, feature matched (s)")
    ax.grid(axis="x", alpha=0.3)
    report.save_figure(fig, figure)


BIAS_KEY = "twin.bias."  # a folder whose one override is a twin.bias factor is a point of a sensitivity curve
SENSITIVE = ("dt-k1", "online")  # the gain a sensitivity curve follows: DT k=1 against Online, seed by seed


def _pairs_with_its_grid(meta: dict, base: dict) -> bool:
    """Whether a folder's DT k=1 pairs seed by seed with the SENSITIVE methods of the grid it is kept against (the
    same engine and seeds; the grid runs both)."""
    return (SENSITIVE[0] in (m["name"] for m in meta["methods"]) and base["engine"] == meta["engine"]
            and base["seeds"] == meta["seeds"] and set(SENSITIVE) <= {m["name"] for m in base["methods"]})


def bias_points(by_name: dict[str, tuple[dict, dict]]) -> dict[tuple[str, str], list[tuple[float, str]]]:
    """(grid, parameter) -> [(factor, folder)] in factor order, factor 1 the grid itself: every folder kept
    against a grid (that runs both SENSITIVE methods) on its engine and seeds whose only override is one twin.bias
    factor and which runs DT k=1."""
    points: dict[tuple[str, str], list[tuple[float, str]]] = {}
    for name, (_, meta) in by_name.items():
        overrides, grid = meta.get("overrides", {}), meta["kept"].get("against")
        if len(overrides) != 1 or not next(iter(overrides)).startswith(BIAS_KEY) or grid not in by_name:
            continue
        if not _pairs_with_its_grid(meta, by_name[grid][1]):
            continue
        key, factor = next(iter(overrides.items()))
        points.setdefault((grid, key.removeprefix(BIAS_KEY)), [(1.0, grid)]).append((float(factor), name))
    return {k: sorted(v) for k, v in sorted(points.items())}


def sensitivity_lines(by_name: dict[str, tuple[dict, dict]], figure: Path) -> list[str]:
    """Per (grid, parameter): DT k=1 minus Online (the grid's Online, seed by seed) per phase at each factor of the
    twin's error, with its 95 % interval (unadjusted), whether the twin helps (lower) or hurts (higher) there, and
    the factors at which it helps; the gains drawn against the factor into `figure`. No bias folder: nothing."""
    points = bias_points(by_name)
    if not points:
        return []
    lines: list[str] = []
    fig = report.new_figure(5.0 * len(points), 3.8)
    for i, ((grid, param), items) in enumerate(points.items()):
        base_stats, base_meta = by_name[grid]
        phases = base_meta["kept"]["phase_names"][1:]
        head = ["factor", "folder", *[f"{p}: DT k=1 − Online (s)" for p in phases]]
        lines += [f"**`{BIAS_KEY}{param}`** (grid `{grid}`, {len(base_meta['seeds'])} seeds):", "",
                  "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        helps: dict[str, list[float]] = {p: [] for p in phases}
        hurts: dict[str, list[float]] = {p: [] for p in phases}
        curves: dict[str, list[tuple[float, float, float]]] = {p: [] for p in phases}
        for factor, folder in items:
            cells = []
            for phase in phases:
                v = _vs(by_name[folder][0], SENSITIVE[0], base_stats, SENSITIVE[1], phase, "mean")
                word = {claims.HOLDS: " **helps**", claims.FAILS: " **hurts**"}.get(v.verdict, "")
                if v.verdict == claims.HOLDS:
                    helps[phase].append(factor)
                elif v.verdict == claims.FAILS:
                    hurts[phase].append(factor)
                curves[phase].append((factor, v.diff_mean, v.diff_ci95))
                cells.append(f"{v.diff_mean:+.2f} ± {v.diff_ci95:.2f} ({100 * v.relative:+.0f} %){word}")
            lines.append("| " + " | ".join([f"{factor:g}", folder, *cells]) + " |")
        lines += ["", "Helps (the whole interval below 0) at factors: " + "; ".join(
            f"{p} {', '.join(f'{f:g}' for f in helps[p]) or 'none'}" for p in phases) + ". Hurts at: " + "; ".join(
            f"{p} {', '.join(f'{f:g}' for f in hurts[p]) or 'none'}" for p in phases) + ".", ""]
        ax = fig.add_subplot(1, len(points), i + 1)
        for j, phase in enumerate(phases):
            xs, ys, errs = (np.array(c, dtype=np.float64) for c in zip(*curves[phase], strict=True))
            ax.errorbar(xs, ys, yerr=np.nan_to_num(errs), marker="o", capsize=3, color=f"C{j}", label=phase)
        ax.axhline(0.0, color="grey", lw=0.8)
        ax.set_xlabel(f"{BIAS_KEY}{param} (1: the twin as it is)")
        ax.set_ylabel("DT k=1 − Online, mean latency (s)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    report.save_figure(fig, figure)
    return lines


KNOWLEDGE_KEY = "twin.knowledge"


def estimated_lines(by_name: dict[str, tuple[dict, dict]]) -> list[str]:
    """Per grid with a folder kept against it whose only override is `twin.knowledge=estimated` (on its engine and
    seeds, running DT k=1): the estimated twin's DT k=1 against the grid's Online and its oracle DT k=1, seed by seed,
    per phase (mean latency). No such folder: nothing."""
    head = ["grid", "folder", "seeds", "phase", "estimated − Online (s)", "estimated − oracle (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = 0
    for name, (stats, meta) in by_name.items():
        grid = meta["kept"].get("against")
        if meta.get("overrides") != {KNOWLEDGE_KEY: "estimated"} or grid not in by_name:
            continue
        base_stats, base = by_name[grid]
        if not _pairs_with_its_grid(meta, base):
            continue
        for phase in base["kept"]["phase_names"][1:]:
            cells = []
            for other in SENSITIVE[1], SENSITIVE[0]:
                v = _vs(stats, SENSITIVE[0], base_stats, other, phase, "mean")
                word = {claims.HOLDS: " **lower**", claims.FAILS: " **higher**"}.get(v.verdict, "")
                cells.append(f"{v.diff_mean:+.2f} ± {v.diff_ci95:.2f} ({100 * v.relative:+.0f} %){word}")
            lines.append("| " + " | ".join([grid, name, str(len(meta["seeds"])), phase, *cells]) + " |")
            rows += 1
    return lines if rows else []


@dataclass(frozen=True)
class Scored:
    """One twin job's prediction and what the physical side then measured over the same window."""

    folder: str
    method: str
    seed: int
    phase: str
    predicted: dict[str, float]  # mean, p90, p99
    realised: dict[str, float]


def scored_jobs(by_name: dict[str, tuple[dict, dict]], tasks_of: dict[str, dict[str, np.ndarray]]) -> list[Scored]:
    """Every kept twin job with a prediction (twinloop.twin.predict), against the physical side's latencies of
    its run in [sync, sync + window): the jobs whose window holds tasks."""
    out = []
    for folder, (_, meta) in by_name.items():
        tasks = tasks_of[folder]
        phases = meta["resolved_scenario"]["phases"]
        for run in (r for r in meta["runs"] if r.get("reported", True)):
            landed = {e.get("job"): e["time_s"] for e in run["events"] if e["kind"] == "sync"}
            for job in (j for j in run["twin"] if j.get("prediction", {}).get("tasks") and j["job_id"] in landed):
                start, end = landed[job["job_id"]], landed[job["job_id"]] + job["prediction"]["window_s"]
                sel = ((tasks["method"] == run["method"]) & (tasks["seed"] == run["seed"])
                       & (tasks["sim_time"] >= start) & (tasks["sim_time"] < end) & np.isfinite(tasks["latency_s"]))
                if not sel.any():
                    continue
                phase = max((p for p in phases if p["start_s"] <= start), key=lambda p: p["start_s"])["name"]
                predicted = {k: job["prediction"][k] for k in ("mean", "p90", "p99")}
                out.append(Scored(folder, run["method"], run["seed"], phase, predicted,
                                  latency_stats(tasks["latency_s"][sel])))
    return out


def calibration_lines(scored: list[Scored], labels: dict[tuple[str, str], str], figure: Path) -> list[str]:
    """Per folder, method and phase: how the twin's predicted mean and P99 compare with the realised ones
    (realised / predicted: mean over jobs ± its 95 % half-width; the jobs within ±25 % of their prediction); the
    jobs' predicted and realised means drawn against each other into `figure`."""
    if not scored:
        return []
    head = ["folder", "method", "phase", "jobs", "predicted mean (s)", "realised mean (s)", "realised / predicted",
            "within ±25 %", "P99 realised / predicted"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple[str, str, str], list[Scored]] = {}
    for job in scored:
        groups.setdefault((job.folder, job.method, job.phase), []).append(job)
    for (folder, method, phase), jobs in groups.items():
        ratio = np.array([j.realised["mean"] / j.predicted["mean"] for j in jobs])
        tail = np.array([j.realised["p99"] / j.predicted["p99"] for j in jobs])
        within = int(np.sum(np.abs(ratio - 1.0) <= 0.25))
        lines.append("| " + " | ".join([
            folder, labels.get((folder, method), method), phase, str(len(jobs)),
            f"{np.mean([j.predicted['mean'] for j in jobs]):.2f}", f"{np.mean([j.realised['mean'] for j in jobs]):.2f}",
            f"{ratio.mean():.2f} ± {report.ci95_half_width(ratio):.2f}".replace(" ± nan", ""),
            f"{within} of {len(jobs)}", f"{tail.mean():.2f}"]) + " |")
    fig = report.new_figure(5.0, 4.5)
    ax = fig.add_subplot()
    for i, folder in enumerate(dict.fromkeys(j.folder for j in scored)):
        mine = [j for j in scored if j.folder == folder]
        ax.scatter([j.predicted["mean"] for j in mine], [j.realised["mean"] for j in mine], s=14, color=f"C{i}",
                   label=folder)
    both = [v for j in scored for v in (j.predicted["mean"], j.realised["mean"])]
    ax.plot([min(both), max(both)], [min(both), max(both)], color="grey", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("predicted mean latency (s)")
    ax.set_ylabel("realised mean latency (s)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    report.save_figure(fig, figure)
    return lines


def binned_means(sim_time: np.ndarray, latency: np.ndarray, bin_s: float, n_bins: int) -> np.ndarray:
    """Mean latency per `bin_s` bin of sim_time (NaN for an empty bin)."""
    ok = np.isfinite(latency)
    bins = np.minimum((sim_time[ok] // bin_s).astype(np.int64), n_bins - 1)
    counts = np.bincount(bins, minlength=n_bins)
    sums = np.bincount(bins, weights=latency[ok], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def plot_over_time(tasks: dict[str, np.ndarray], methods: list[str], out_path: Path, phase_starts: list[float],
                   labels: dict[str, str], reference_dir: Path | None = None, bin_s: float = 100.0) -> str:
    """Per method: the per-seed means of each `bin_s` bin, averaged over seeds, with a 95 % band; the reference's
    own runs binned the same way (dashed) where `reference_dir` holds them. Returns what was drawn, in words."""
    duration = float(np.max(tasks["sim_time"])) if len(tasks["sim_time"]) else 0.0
    n_bins = max(1, math.ceil(duration / bin_s))
    centres = (np.arange(n_bins) + 0.5) * bin_s
    fig = report.new_figure(10.0, 4.5)
    ax = fig.add_subplot()
    for i, method in enumerate(methods):
        sel = tasks["method"] == method
        seeds = sorted(set(tasks["seed"][sel].tolist()))
        per_seed = np.array([binned_means(tasks["sim_time"][sel & (tasks["seed"] == s)],
                                          tasks["latency_s"][sel & (tasks["seed"] == s)], bin_s, n_bins) for s in seeds])
        mean = np.nanmean(per_seed, axis=0)
        half = np.array([report.ci95_half_width(col[np.isfinite(col)]) for col in per_seed.T])
        ax.plot(centres, mean, color=f"C{i}", lw=1.4, label=f"{labels.get(method, method)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})")
        if np.isfinite(half).any():
            ax.fill_between(centres, mean - half, mean + half, color=f"C{i}", alpha=0.25, lw=0)
    drawn = "no reference traces (drawn only next to full-length runs of Table I's phases, with --reference-data)"
    if reference_dir is not None:
        found = [(m, Path(reference_dir) / f) for m, f in REFERENCE_TRACES.items() if m in methods]
        found = [(m, f) for m, f in found if f.is_file()]
        for m, path in found:
            ref = np.genfromtxt(path, delimiter=",", names=True, usecols=("sim_time", "latency_s"))
            ax.plot(centres, binned_means(ref["sim_time"], ref["latency_s"], bin_s, n_bins), ls="--", lw=1.0,
                    color=f"C{methods.index(m)}", label=f"{labels.get(m, m)}, the reference's run")
        if found:
            drawn = "dashed: the reference's own runs (" + ", ".join(p.name for _, p in found) + "), binned the same way"
    for start in phase_starts:
        ax.axvline(start, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("simulation time (s)")
    ax.set_ylabel(f"mean latency per {bin_s:g} s (s)")
    ax.set_ylim(bottom=0)  # linear: an interval's lower end may reach below zero with few seeds
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    report.save_figure(fig, out_path)
    return drawn


def _is_trigger_baseline(name: str) -> bool:
    """A twin that triggers on a schedule of its own (dt-k<k>, dt-oracle): what a change detector is held against."""
    spec = parse_method(name)
    return spec.oracle or (spec.k is not None and not spec.multi and not spec.exploit)


Pair = tuple[str, dict, str, dict, str]  # (text, stats, method, baseline's stats, baseline), as paired_lines takes
Side = tuple[str, dict, str]  # (the label a pair's text gives it, its folder's metadata, method): its twin jobs


def _own_pairs(stats: dict, meta: dict, table_i: bool) -> tuple[list[Pair], list[Side]]:
    """Comparisons within one grid that the paper's claims do not make: each change-detecting method against every
    fixed schedule, the oracle and Online; outside Table I's phases, every method against Online too."""
    labels = {m["name"]: m["label"] for m in meta["methods"]}
    pairs, sides = [], []
    for m in labels:
        detect = parse_method(m).detect
        baselines = [b for b in labels if b != m and (b == "online" or detect and _is_trigger_baseline(b))]
        for b in baselines if detect or not table_i else []:
            pairs.append((f"{labels[m]} - {labels[b]}", stats, m, stats, b))
            sides += [(labels[m], meta, m), (labels[b], meta, b)]
    return pairs, sides


def _cross_pairs(name: str, by_name: dict[str, tuple[dict, dict]]) -> tuple[list[Pair], list[Side]]:
    """A folder kept against a grid of the same engine, against that grid seed by seed: each method against
    itself there, Online and DT k=1 and 2 (an Offline variant also against Offline); a change-detecting method also against every fixed schedule and oracle
    there and in every other folder kept against the same grid with the same world (`_same_world`: a schedule of
    another k, the oracle)."""
    stats, meta = by_name[name]
    against = meta["kept"]["against"]
    base_meta = by_name[against][1]
    if base_meta["engine"] != meta["engine"]:  # across engines: compared task by task instead
        return [], []
    siblings = [against, *(f for f, (_, m) in by_name.items() if f not in (name, against) and m["kept"].get("against")
                           == against and m["engine"] == meta["engine"] and _same_world(m, meta))]
    pairs, sides = [], []
    for m in (x["name"] for x in meta["methods"]):
        label = f"{_label(meta, m)} ({name})"
        detect = parse_method(m).detect
        for folder in siblings:
            other_stats, other_meta = by_name[folder]
            others = [x["name"] for x in other_meta["methods"]]
            variant = ["offline"] if parse_method(m).offline else []  # an Offline variant: also against Offline
            fixed = list(dict.fromkeys([m, *variant, "online", "dt-k1", "dt-k2"])) if folder == against else []
            for b in dict.fromkeys([*fixed, *(x for x in others if detect and _is_trigger_baseline(x))]):
                if b in others:
                    pairs.append((f"{label} - {_label(other_meta, b)} ({folder})", stats, m, other_stats, b))
                    sides += [(label, meta, m), (f"{_label(other_meta, b)} ({folder})", other_meta, b)]
    return pairs, sides


def bound_rows(name: str, by_name: dict[str, tuple[dict, dict]]) -> tuple[dict, list[str], dict[str, str]]:
    """The baselines (twinloop.methods.BASELINES) kept against grid `name` on its engine, world and seeds, as rows of
    its own table: their per-seed statistics, names and labels (each label naming the folder that keeps it)."""
    stats, meta = by_name[name]
    rows: dict = {}
    methods, labels = [], {}
    for folder, (other_stats, other) in by_name.items():
        if (other["kept"].get("against") != name or other["engine"] != meta["engine"]
                or other["seeds"] != meta["seeds"] or not _same_world(other, meta)):
            continue
        for m in (x["name"] for x in other["methods"] if x["name"] in BASELINES and x["name"] not in labels):
            methods.append(m)
            labels[m] = f"{_label(other, m)} ({folder})"
            rows.update({key: value for key, value in other_stats.items() if key[0] == m})
    return rows, methods, labels


def _same_world(meta_a: dict, meta_b: dict) -> bool:
    """Whether two kept grids ran the same world: their scenarios differ at most in the trigger offsets (which only
    fixed schedules read; an ablation's override changes more)."""
    def world(meta: dict) -> dict:
        data = parse_scenario(meta["resolved_scenario"]).model_dump()
        del data["twin"]["trigger_offsets_s"]
        return data

    return world(meta_a) == world(meta_b)


def _label(meta: dict, method: str) -> str:
    return next(m["label"] for m in meta["methods"] if m["name"] == method)


def synced_jobs(meta: dict, method: str) -> list[int]:
    """Per run of `method`, in the order kept, the twin jobs that synced (its sync events: both engines record
    them)."""
    return [sum(e["kind"] == "sync" for e in run["events"]) for run in meta["runs"] if run["method"] == method]


def job_count_line(sides: list[Side]) -> str:
    """How many twin jobs synced per run for each method in a section's comparisons that used the twin at all."""
    counts = {label: synced_jobs(meta, method) for label, meta, method in sides}
    cells = [f"{label} {np.mean(n):.1f}" + (f" ({min(n)}-{max(n)})" if min(n) != max(n) else "")
             for label, n in counts.items() if n and max(n) > 0]
    return "Twin jobs that synced per run (mean, fewest-most over seeds): " + "; ".join(cells) + "." if cells else ""


def write_results_md(root: Path, out: Path, reference_dir: Path | None = None) -> list[Path]:
    """docs/RESULTS.md (and its figures, next to it under results/) from every kept folder under `root`;
    `reference_dir`: the reference's result files, drawn next to ours where present."""
    root, out = Path(root), Path(out)
    folders = sorted(p.parent for p in root.glob(f"*/{META_FILE}"))
    if not folders:
        raise ResultsError(f"no kept results under {root} (twinloop keep RUN_DIR {root}/NAME)")
    lines = ["# Results", "", f"Regenerated by `twinloop report {root} --out {out}` from the kept runs under "
             f"`{root}/` alone; do not edit by hand (the discussion comes from `{root}/{NOTES_FILE}`).", ""]
    loaded = [(folder, *load(folder)) for folder in folders]  # every folder readable before anything is written
    loaded.sort(key=lambda f: ("against" in f[2]["kept"], SCENARIO_ORDER.get(f[2]["scenario"], len(SCENARIO_ORDER)),
                               f[0].name))  # the grids first (reference, paper, others), then what pairs with them
    lines += ["Contents: " + ", ".join(f"[{f.name}](#{f.name})" for f, _, _ in loaded) + ".", ""]
    figures = out.parent / "results"
    figures.mkdir(parents=True, exist_ok=True)
    by_name = {folder.name: (claims.per_seed_stats(tasks), meta) for folder, tasks, meta in loaded}
    tasks_of = {folder.name: tasks for folder, tasks, _ in loaded}
    written = []
    for folder, tasks, meta in loaded:
        stats = by_name[folder.name][0]
        methods = [m["name"] for m in meta["methods"]]
        labels = {m["name"]: m["label"] for m in meta["methods"]}
        phases = meta["kept"]["phase_names"]
        seeds = meta["seeds"]
        table_i = phases == TABLE_I_PHASES
        bounds, bound_methods, bound_labels = ({}, [], {}) if "against" in meta["kept"] else bound_rows(folder.name,
                                                                                                       by_name)
        overrides = ", ".join(f"`{k}={v}`" for k, v in meta.get("overrides", {}).items())
        lines += [f"## {folder.name}", "",
                  f"Scenario `{meta['scenario']}`{f' with {overrides}' if overrides else ''}, engine "
                  f"`{meta['engine']}`, time scale {meta['time_scale']:g}, seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}), "
                  f"commit(s) {', '.join(sorted({f['commit'] for f in meta['kept']['from']}))}, "
                  f"{meta['versions'].get('torch', '?')} torch, {meta['wall_s_total'] / 60:.0f} min on the machine "
                  "that ran it.", "",
                  "Latency (s): mean over seeds ± 95 % CI half-width (Student t)"
                  + ("; the paper's Table I in brackets." if table_i else "."), "",
                  *table_lines({**stats, **bounds}, [*methods, *bound_methods], phases, {**labels, **bound_labels},
                               report.paper_table_i() if table_i else None), ""]
        if len(found := claim_lines(stats, labels, report.paper_table_i() if table_i else None)) > 2:
            lines += ["### The paper's claims (paired per-seed differences)", "", *found, ""]
        pairs, sides = _own_pairs(stats, meta, table_i)
        if against := meta["kept"].get("against"):
            if against not in by_name:
                raise ResultsError(f"{folder} is kept against {against}, which is not under {root}")
            cross, cross_sides = _cross_pairs(folder.name, by_name)
            pairs, sides = pairs + cross, sides + cross_sides
        if pairs:
            jobs = job_count_line(sides)
            lines += ["### Paired per-seed differences (s)", "", *paired_lines(pairs, phases[1:]), "",
                      *([jobs, ""] if jobs else [])]
        if against and by_name[against][1]["engine"] != meta["engine"]:
            lines += [f"### Task by task against {against} (engine `{by_name[against][1]['engine']}`)", "",
                      *identity_lines(tasks, tasks_of[against], labels), ""]
        for method in (m for m in methods if parse_method(m).detect):
            delays = figures / f"{folder.name}-{method}-delays.png"
            lines += [f"### Change detection ({labels[method]})", "", *detection_lines(meta, method, delays), "",
                      f"![detection delays]({delays.relative_to(out.parent)})", ""]
            written.append(delays)
        rows = report.phase_table(tasks, methods, phases)
        bars = figures / f"{folder.name}-phase-means.png"
        report.plot_phase_means(rows, bars, labels)
        over_time = figures / f"{folder.name}-over-time.png"
        starts = [p["start_s"] for p in meta["resolved_scenario"]["phases"][1:]]
        scale = meta["time_scale"]  # the reference ran at full length: its traces only next to full-length runs
        shown = plot_over_time(tasks, [m for m in ("online", "dt-k1", "dt-detect") if m in methods] or methods[:2],
                               over_time, starts, labels, reference_dir if scale == 1 and table_i else None,
                               bin_s=100.0 * scale)
        written += [bars, over_time]
        lines += [f"![phase means]({bars.relative_to(out.parent)})", "",
                  f"Mean latency per {100 * scale:g} s over time, mean over seeds with its 95 % band; {shown}.", "",
                  f"![over time]({over_time.relative_to(out.parent)})", ""]
    sensitivity = figures / "twin-bias-sensitivity.png"
    if found := sensitivity_lines(by_name, sensitivity):
        lines += ["## How wrong may the twin be? (`twin.bias`)", "",
                  "Each folder runs DT k=1 with one of the twin's parameters multiplied by a factor (`--set "
                  f"{BIAS_KEY}<parameter>=F`, twinloop.twin.twin_world), paired seed by seed with the Online of the grid "
                  "it is kept against; factor 1 is that grid's own DT k=1. A negative difference: the twin helps.", "",
                  *found, f"![twin bias sensitivity]({sensitivity.relative_to(out.parent)})", ""]
        written.append(sensitivity)
    if found := estimated_lines(by_name):
        lines += ["## The estimated twin on each grid (`twin.knowledge=estimated`)", "",
                  "DT k=1 with a twin that estimates the world from what the physical side emits (twinloop.estimate; "
                  "docs/model.md), paired seed by seed with the Online and the oracle DT k=1 of the grid it is kept "
                  "against. **lower**: the whole 95 % interval (unadjusted) below 0.", "", *found, ""]
    calibration = figures / "twin-calibration.png"
    labels_of = {(f, m["name"]): m["label"] for f, (_, meta) in by_name.items() for m in meta["methods"]}
    if found := calibration_lines(scored_jobs(by_name, tasks_of), labels_of, calibration):
        lines += ["## Are the twin's predictions right? (calibration)", "",
                  "Each twin job predicts the latency the physical side will see in the window after its sync "
                  "(`twin.predict_window_s`, twinloop.twin.predict: the twin's world played from Phi with the "
                  "synced agents), scored against the physical side's tasks of that window; per kept folder, "
                  "method and the phase the sync landed in.", "", *found, "",
                  f"![twin calibration]({calibration.relative_to(out.parent)})", ""]
        written.append(calibration)
    notes = root / NOTES_FILE
    if notes.is_file():
        lines += [notes.read_text().rstrip(), ""]
    lines += [report.PERCENTILE_RULE, ""]
    out.write_text("\n".join(lines))
    return [out, *written]
