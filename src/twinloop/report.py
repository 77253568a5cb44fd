"""Table I reporting: per-task CSV I/O, per-phase latency statistics, markdown/CSV tables and plots.

Percentiles follow the reference implementation's rule (see :func:`percentile_rank`), which is how the
paper's Table I was computed.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from twinloop.latency import latency_stats, percentile_rank
from twinloop.records import TASK_FIELDS, RunRecords

# tasks.csv: which run, the task record's fields (twinloop.records), its phase's name
TASK_COLUMNS = ["method", "seed", *TASK_FIELDS, "phase_name"]

STR_COLUMNS = ("method", *(n for n, kind in TASK_FIELDS.items() if kind is str), "phase_name")
INT_COLUMNS = ("seed", *(n for n, kind in TASK_FIELDS.items() if kind is int))
FLOAT_COLUMNS = tuple(n for n, kind in TASK_FIELDS.items() if kind is float)

PAPER_PHASES = ["Warmup", "Phase 1", "Phase 2", "Phase 3"]
STATS = ("mean", "p90", "p99")

PERCENTILE_RULE = ("Percentile rule: P90/P99 are element int(n*q) (clamped to n-1) of the ascending-sorted "
                   "finite latencies, without interpolation, as in the reference code behind the paper's Table I.")

# Two-sided 95 % Student-t quantiles t_{0.975, dof} for dof = 1..30; 1.96 beyond.
_T95 = [12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
        2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
        2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423]


def t95(dof: int) -> float:
    """Two-sided 95 % Student-t quantile for ``dof`` degrees of freedom (table for 1..30, 1.96 beyond)."""
    if dof < 1:
        return math.nan
    return _T95[dof - 1] if dof <= len(_T95) else 1.96


def ci95_half_width(samples: np.ndarray) -> float:
    """Half-width t(N-1) * sd / sqrt(N) of a 95 % confidence interval of the mean; NaN for N < 2."""
    x = np.asarray(samples, dtype=np.float64)
    n = x.size
    if n < 2:
        return math.nan
    return t95(n - 1) * float(np.std(x, ddof=1)) / math.sqrt(n)


def pi95_half_width(samples: np.ndarray) -> float:
    """Half-width t(N-1) * sd * sqrt(1 + 1/N) of a 95 % prediction interval for one more draw; NaN for N < 2.

    One more run of the same method: its spread (sd) plus the uncertainty of the mean it scatters around."""
    x = np.asarray(samples, dtype=np.float64)
    n = x.size
    if n < 2:
        return math.nan
    return t95(n - 1) * float(np.std(x, ddof=1)) * math.sqrt(1.0 + 1.0 / n)


def regularized_beta(x: float, a: float, b: float) -> float:
    """The regularized incomplete beta function I_x(a, b), for a, b > 0 and x in [0, 1] (no scipy here)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    front = math.exp(log_front)
    if x < (a + 1.0) / (a + b + 2.0):  # where the continued fraction converges fast; else use the symmetry
        return front * _beta_continued_fraction(x, a, b) / a
    return 1.0 - front * _beta_continued_fraction(1.0 - x, b, a) / b


def _beta_continued_fraction(x: float, a: float, b: float) -> float:
    """The continued fraction of I_x(a, b), by the modified Lentz method (Numerical Recipes, betacf)."""
    tiny, eps = 1e-300, 1e-15

    def nonzero(v: float) -> float:
        return v if abs(v) > tiny else tiny

    c, d = 1.0, 1.0 / nonzero(1.0 - (a + b) * x / (a + 1.0))
    h = d
    for m in range(1, 1000):
        for coef in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),  # the even step, then the odd one
                     -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 / nonzero(1.0 + coef * d)
            c = nonzero(1.0 + coef / c)
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def t_cdf(t: float, dof: float) -> float:
    """P(T <= t) for Student's t with ``dof`` degrees of freedom (t may be +-inf)."""
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * regularized_beta(dof / (dof + t * t), 0.5 * dof, 0.5)  # P(T > |t|)
    return 1.0 - tail if t > 0 else tail


# ----------------------------------------------------------------------------------------------- CSV I/O


def _format_cell(column: str, value: object) -> str:
    if column in FLOAT_COLUMNS:
        return repr(float(value))  # shortest repr that round-trips exactly
    if column in INT_COLUMNS:
        return str(int(value))
    return str(value)


def write_tasks_csv(path: Path, rows: Iterable[dict]) -> None:
    """Write per-task records to ``path`` with header TASK_COLUMNS; floats are written losslessly (repr)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(TASK_COLUMNS)
        for row in rows:
            writer.writerow([_format_cell(col, row[col]) for col in TASK_COLUMNS])


def task_columns(runs: Iterable[RunRecords], phase_names: list[str]) -> dict[str, np.ndarray]:
    """The tasks of every run as TASK_COLUMNS arrays (what tasks.csv holds), in run order."""
    cols: dict[str, list] = {c: [] for c in TASK_COLUMNS}
    for run in runs:
        for r in run.records:
            for name, value in (("method", run.method), ("seed", run.seed), *asdict(r).items(),
                                ("phase_name", phase_names[r.phase])):
                cols[name].append(value)
    return {c: np.array(v, dtype=str if c in STR_COLUMNS else np.int64 if c in INT_COLUMNS else np.float64)
            for c, v in cols.items()}


def write_tasks_csv_columns(path: Path, cols: dict[str, np.ndarray]) -> None:
    write_tasks_csv(path, ({c: cols[c][i] for c in TASK_COLUMNS} for i in range(len(cols["task_id"]))))


def read_tasks_csv(path: Path) -> dict[str, np.ndarray]:
    """Read a tasks CSV into column arrays (str for method/vehicle/phase_name, int64 ints, float64 floats)."""
    with Path(path).open(newline="") as fh:
        reader = csv.DictReader(fh)
        raw: dict[str, list[str]] = {col: [] for col in TASK_COLUMNS}
        for row in reader:
            for col in TASK_COLUMNS:
                raw[col].append(row[col])
    out: dict[str, np.ndarray] = {}
    for col in TASK_COLUMNS:
        if col in FLOAT_COLUMNS:
            out[col] = np.array([float(v) for v in raw[col]], dtype=np.float64)
        elif col in INT_COLUMNS:
            out[col] = np.array([int(v) for v in raw[col]], dtype=np.int64)
        else:
            out[col] = np.array(raw[col], dtype=str)
    return out


# ------------------------------------------------------------------------------------------- statistics


def latency_bins(sim_time: np.ndarray, latency: np.ndarray, bin_s: float) -> dict[str, np.ndarray]:
    """Latency over time: per ``bin_s`` bin of sim_time that has tasks with a finite latency, its start
    (``start_s``), task count (``n``), ``mean``, ``p90`` and ``p99`` (the reference's percentile rule)."""
    sim_time = np.asarray(sim_time, dtype=np.float64)
    latency = np.asarray(latency, dtype=np.float64)
    sel = np.isfinite(latency) & np.isfinite(sim_time)
    if not sel.any():
        return {k: np.zeros(0, dtype=np.int64 if k == "n" else np.float64) for k in ("start_s", "n", *STATS)}
    bins = np.floor(sim_time[sel] / bin_s).astype(np.int64)
    bins -= min(bins.min(), 0)  # negative times (should not happen) start at bin 0
    counts = np.bincount(bins)
    sums = np.bincount(bins, weights=latency[sel])
    filled = np.flatnonzero(counts)
    per_bin = np.split(latency[sel][np.argsort(bins, kind="stable")], np.cumsum(counts[filled])[:-1])
    return {"start_s": filled * bin_s, "n": counts[filled], "mean": sums[filled] / counts[filled],
            "p90": np.array([percentile_rank(b, 0.90) for b in per_bin]),
            "p99": np.array([percentile_rank(b, 0.99) for b in per_bin])}


def phase_table(tasks: dict[str, np.ndarray], methods: list[str], phase_names: list[str]) -> list[dict]:
    """Per (method, phase) latency statistics, methods and phases in the given order.

    Each row has ``method, phase, n, n_nonfinite, seeds, mean, p90, p99`` pooled over all seeds (non-finite
    latencies are skipped and counted in ``n_nonfinite``). When the tasks hold more than one seed, each row
    also has, for every statistic s in mean/p90/p99, ``s_seed_mean`` (mean across seeds of the per-seed
    statistic) and ``s_ci95`` (half-width of the Student-t 95 % CI across seeds). Seeds with no finite
    latency in a cell are left out of the per-seed summary.
    """
    method_col = np.asarray(tasks["method"]).astype(str)
    seed_col = np.asarray(tasks["seed"])
    phase_col = np.asarray(tasks["phase"])
    latency = np.asarray(tasks["latency_s"], dtype=np.float64)
    multi_seed = np.unique(seed_col).size > 1

    rows = []
    for method in methods:
        for phase_idx, phase_name in enumerate(phase_names):
            cell = (method_col == method) & (phase_col == phase_idx)
            finite = cell & np.isfinite(latency)
            row = {"method": method, "phase": phase_name, "n": int(finite.sum()),
                   "n_nonfinite": int(cell.sum() - finite.sum()), "seeds": int(np.unique(seed_col[cell]).size)}
            row.update(latency_stats(latency[finite]))
            if multi_seed:
                per_seed = [latency_stats(latency[finite & (seed_col == s)]) for s in np.unique(seed_col[finite])]
                for stat in STATS:
                    values = np.array([ps[stat] for ps in per_seed], dtype=np.float64)
                    row[f"{stat}_seed_mean"] = float(np.mean(values)) if values.size else math.nan
                    row[f"{stat}_ci95"] = ci95_half_width(values)
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------- tables


def paper_table_i() -> dict[str, list[float]]:
    """The paper's Table I: {row label: [mean, P90, P99] x (Warmup, Phase 1, Phase 2, Phase 3)} in seconds."""
    return {
        "Random": [7.404, 15.180, 37.575, 113.712, 349.580, 606.062,
                   1141.270, 3324.453, 4571.616, 558.378, 1576.397, 1793.818],
        "Online": [6.731, 13.065, 30.003, 18.293, 43.060, 82.834, 11.856, 19.785, 66.930, 4.240, 7.708, 18.031],
        "Offline": [4.282, 7.045, 13.793, 27.031, 55.224, 95.262, 36.974, 74.408, 133.062, 5.741, 10.168, 49.572],
        "Exploit (T_DT=250)": [6.342, 12.896, 24.270, 11.626, 22.922, 44.726,
                               14.020, 22.594, 66.986, 4.395, 7.770, 17.228],
        "Exploit (T_DT=500)": [6.944, 13.335, 36.308, 9.678, 17.431, 36.053,
                               10.979, 18.629, 35.848, 4.567, 8.496, 18.340],
        "DT k=1 (T_DT=500)": [6.689, 13.075, 27.602, 10.187, 19.396, 39.223,
                              10.529, 16.761, 29.889, 4.532, 8.570, 18.134],
        "DT k=2 (T_DT=500)": [6.338, 12.645, 23.575, 8.320, 15.071, 30.482,
                              10.698, 17.372, 34.961, 4.380, 7.905, 18.619],
        "DT k=4 (T_DT=500)": [6.699, 13.848, 24.999, 9.676, 16.705, 34.632,
                              12.151, 20.517, 45.506, 4.683, 8.600, 18.753],
        "DT multi k=1 (T_DT=500)": [7.067, 14.326, 30.676, 9.828, 17.541, 36.990,
                                    11.386, 18.795, 38.182, 4.859, 8.808, 21.141],
        "DT multi k=2 (T_DT=500)": [6.508, 12.980, 24.445, 8.448, 14.238, 27.291,
                                    12.986, 21.114, 44.444, 4.523, 8.433, 18.401],
    }


def _ordered(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _md_header(phases: list[str]) -> list[str]:
    cols = ["Method"]
    for phase in phases:
        cols += [f"{phase} Mean", "P90", "P99"]
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]


def _md_line(label: str, cells: list[str]) -> str:
    return "| " + " | ".join([label, *cells]) + " |"


def _fmt(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.3f}"


def _cell(row: dict, stat: str) -> str:
    """One seed: the statistic; several: the mean of the per-seed statistics ± its 95 % half-width."""
    ci = row.get(f"{stat}_ci95")
    if row.get("seeds", 1) > 1 and ci is not None and math.isfinite(ci):
        return f"{_fmt(row[f'{stat}_seed_mean'])} ± {_fmt(ci)}"
    return _fmt(row[stat])


def write_table(rows: list[dict], out_dir: Path, labels: dict[str, str] | None = None,
                paper: dict[str, list[float]] | None = None) -> None:
    """Write ``out_dir/table.csv`` (every field of every row) and ``out_dir/table.md``.

    The markdown has one line per method with Mean/P90/P99 per phase (3 decimals; over several seeds the mean
    of the per-seed statistics ± its 95 % half-width). With ``paper`` ({label: 12 numbers}), a "Paper Table I" table and a table of the
    ratio ours/paper per cell (for methods whose display label is in ``paper``) follow. A final line states
    the percentile rule.
    """
    labels = labels or {}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    fields = _ordered(key for row in rows for key in row)
    with (out_dir / "table.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)

    methods = _ordered(row["method"] for row in rows)
    phases = _ordered(row["phase"] for row in rows)
    by_key = {(row["method"], row["phase"]): row for row in rows}

    lines = ["## Latency per phase (s)", "", *_md_header(phases)]
    for method in methods:
        cells = [_cell(by_key[(method, phase)], stat) if (method, phase) in by_key else "-"
                 for phase in phases for stat in STATS]
        lines.append(_md_line(labels.get(method, method), cells))

    if paper:
        lines += ["", "## Paper Table I (s)", "", *_md_header(PAPER_PHASES)]
        for label, values in paper.items():
            lines.append(_md_line(label, [_fmt(v) for v in values]))

        compared = phases[:len(PAPER_PHASES)]
        lines += ["", "## Ratio ours / paper", "", *_md_header(compared)]
        for method in methods:
            label = labels.get(method, method)
            if label not in paper:
                continue
            cells = []
            for p, phase in enumerate(compared):
                row = by_key.get((method, phase))
                for s, stat in enumerate(STATS):
                    ref = paper[label][3 * p + s]
                    cells.append(_fmt(row[stat] / ref) if row is not None and ref else "-")
            lines.append(_md_line(label, cells))

    lines += ["", PERCENTILE_RULE, ""]
    (out_dir / "table.md").write_text("\n".join(lines))


# ----------------------------------------------------------------------------------------------- plots


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out_path: Path) -> None:
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=150)


def plot_phase_means(rows: list[dict], out_path: Path, labels: dict[str, str] | None = None) -> None:
    """Grouped bar chart of mean latency per phase (x = phases, one bar per method), log y; over several seeds
    each bar is the mean of the per-seed means with its 95 % interval as whiskers."""
    labels = labels or {}
    methods = _ordered(row["method"] for row in rows)
    phases = _ordered(row["phase"] for row in rows)
    by_key = {(row["method"], row["phase"]): row for row in rows}

    fig = new_figure(max(6.0, 1.6 * len(phases) + 0.3 * len(methods)), 4.5)
    ax = fig.add_subplot()
    x = np.arange(len(phases))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        cells = [by_key.get((method, phase), {}) for phase in phases]
        means = np.array([c.get("mean_seed_mean", c.get("mean", math.nan)) for c in cells], dtype=np.float64)
        ci = np.array([c.get("mean_ci95", math.nan) for c in cells], dtype=np.float64)
        yerr = None
        if np.isfinite(ci).any():
            ci = np.nan_to_num(ci, nan=0.0)
            yerr = np.vstack([np.minimum(ci, 0.999 * np.nan_to_num(means)), ci])  # keep log-scale bars > 0
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=yerr, capsize=2,
               color=f"C{i % 10}", label=labels.get(method, method))
    ax.set_xticks(x, phases)
    ax.set_yscale("log")
    ax.set_ylabel("mean latency (s)")
    ax.grid(axis="y", which="both", alpha=0.3)
    ax.legend(fontsize="small", ncols=2)
    save_figure(fig, out_path)


def plot_trajectory(tasks: dict[str, np.ndarray], methods: list[str], out_path: Path,
                    phase_bounds: list[float], events: dict[str, list[dict]] | None = None,
                    bin_s: float = 100.0, labels: dict[str, str] | None = None) -> None:
    """Mean latency per ``bin_s`` bin of sim_time for each method (pooled over seeds), one line each.

    Phase boundaries are dashed vertical lines; ``events[method]`` entries ({"kind": "trigger"|"sync",
    "time_s"}) are drawn as triangles (triggers) and ticks (syncs) near the bottom in the method's colour.
    The y range is clipped at the 99th percentile of all plotted bin means so a single spike does not
    flatten the other curves.
    """
    labels = labels or {}
    events = events or {}
    method_col = np.asarray(tasks["method"]).astype(str)
    sim_time = np.asarray(tasks["sim_time"], dtype=np.float64)
    latency = np.asarray(tasks["latency_s"], dtype=np.float64)

    fig = new_figure(10.0, 4.5)
    ax = fig.add_subplot()
    all_means = []
    for i, method in enumerate(methods):
        binned = latency_bins(sim_time[method_col == method], latency[method_col == method], bin_s)
        if not len(binned["n"]):
            continue
        ax.plot(binned["start_s"] + 0.5 * bin_s, binned["mean"], color=f"C{i % 10}", lw=1.2,
                label=labels.get(method, method))
        all_means.append(binned["mean"])

    for bound in phase_bounds:
        ax.axvline(bound, color="grey", ls="--", lw=0.8)

    # events in axes-fraction y so they sit at the bottom regardless of the y range
    to_axes = ax.get_xaxis_transform()
    any_event = False
    for i, method in enumerate(methods):
        for kind, marker, y in (("trigger", "^", 0.02), ("sync", "|", 0.06)):
            times = [e["time_s"] for e in events.get(method, []) if e.get("kind") == kind]
            if times:
                any_event = True
                ax.plot(times, np.full(len(times), y), ls="none", marker=marker, ms=5, alpha=0.8,
                        color=f"C{i % 10}", transform=to_axes)

    if all_means:
        top = percentile_rank(np.concatenate(all_means), 0.99)
        if math.isfinite(top) and top > 0:
            ax.set_ylim(0.0, 1.05 * top)
    ax.set_xlabel("simulation time (s)")
    ax.set_ylabel(f"mean latency per {bin_s:g} s bin (s)")
    ax.grid(alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    if any_event:
        handles += [Line2D([], [], ls="none", marker="^", color="grey"),
                    Line2D([], [], ls="none", marker="|", color="grey")]
        names += ["DT trigger", "twin sync"]
    if handles:
        ax.legend(handles, names, fontsize="small", ncols=2)
    save_figure(fig, out_path)


# ---------------------------------------------------------------------------------------- a run's outputs
OUTPUTS = ["tasks.csv", "table.csv", "table.md", "phase_means.png", "trajectory.png", "run.json"]


def write_run_outputs(out_dir: Path, phase_names: list[str], phase_starts: list[float], duration_s: float,
                      runs: list[RunRecords], labels: dict[str, str], meta: dict,
                      paper: dict[str, list[float]] | None = None) -> None:
    """The one writer of a run's outputs, for both engines: tasks.csv, table.md/csv, phase_means.png,
    trajectory.png and run.json (`meta`, written last and renamed into place: its presence means every
    file is whole). `runs` in output order; methods are labelled by `labels` in their first-seen order."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = task_columns(runs, phase_names)
    write_tasks_csv_columns(out_dir / "tasks.csv", cols)
    methods = _ordered(run.method for run in runs)
    if len(cols["task_id"]):
        table = phase_table(cols, methods, phase_names)
        write_table(table, out_dir, labels, paper)
        plot_phase_means(table, out_dir / "phase_means.png", labels)
        first_seed = {}
        for run in runs:
            first_seed.setdefault(run.method, run.events)
        traj = [m for m in methods if m == "online" or m.startswith("dt-")] or methods
        plot_trajectory(cols, traj, out_dir / "trajectory.png", phase_starts, first_seed,
                        bin_s=max(duration_s / 35, 1.0), labels=labels)
    tmp = out_dir / "run.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1, default=_json_default))
    tmp.replace(out_dir / "run.json")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj).__name__)
