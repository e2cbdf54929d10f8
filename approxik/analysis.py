"""Figures and tables from result files: learning curves (the paper's figures a-c), reward surfaces (figure g),
IK comparisons, and the statistics they share with ``summary.json``.

Pure: it reads an output folder (``episodes.parquet``, ``summary.json``) or arrays and writes figures and
``report.md``. matplotlib (a dependency of the package) is imported only when a figure is drawn.
"""
from __future__ import annotations

import io
import json
import os

import numpy as np
import pyarrow.parquet as pq

from .problems import definition as _definition

__all__ = [
    "TABLE_EPISODES",
    "best_so_far_curves",
    "episodes_to_reach",
    "learning_curves_figure",
    "load",
    "plot_compare_ik",
    "plot_learning_curves",
    "plot_study",
    "plot_surface",
    "report",
    "report_table",
    "save_figure",
    "sem",
    "study_report",
    "study_table",
    "write_file",
]

SPACE_COLORS = {"joint": "#1f77b4", "cartesian-approx": "#2ca02c", "cartesian-exact": "#d62728"}
SPACE_LABELS = {"joint": "joint space", "cartesian-approx": "Cartesian, approximate IK",
                "cartesian-exact": "Cartesian, exact IK"}
#: Episodes of the report table (those within the budget, plus the budget itself).
TABLE_EPISODES = (100, 200, 500, 1000, 2000)


def sem(values):
    """Standard error of the mean (std with ddof = 1 over sqrt(n)); 0 for a single value."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return 0.0
    return float(np.std(values, ddof=1) / np.sqrt(len(values)))


def best_so_far_curves(cols, space):
    """Best-so-far reward per run of one space: array (n_runs, n_episodes) (runs of unequal length cut)."""
    runs: dict = {}
    for s, run, ep, b in zip(cols["space"], cols["run"], cols["episode"], cols["best_so_far"]):
        if s == space:
            runs.setdefault(run, []).append((ep, b))
    if not runs:
        return np.zeros((0, 0))
    curves = [np.array([b for _, b in sorted(v)]) for _, v in sorted(runs.items())]
    n = min(len(c) for c in curves)
    return np.array([c[:n] for c in curves])


def _symlog(ax):
    """A symmetric log scale on the y axis (linear within +-1) with labelled ticks at 1, 2 and 5 times each power
    of ten (matplotlib's default labels only the powers, which leaves one or two labels on a reward axis).
    """
    from matplotlib.ticker import FuncFormatter, SymmetricalLogLocator

    ax.set_yscale("symlog", linthresh=1.0)
    ax.yaxis.set_major_locator(SymmetricalLogLocator(base=10, linthresh=1.0, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_locator(SymmetricalLogLocator(base=10, linthresh=1.0, subs=tuple(range(1, 10))))


def _plt():
    import matplotlib  # here, not at the top: it takes about a second to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_file(path, data):
    """Write ``data`` (bytes or str) to ``path`` with mode 0644 whatever the umask, never through a symbolic link
    (one planted at ``path`` is an OSError, nothing is written elsewhere).
    """
    if isinstance(data, str):
        data = data.encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o644)
        f.write(data)


def save_figure(fig, path):
    """Write ``fig`` as PNG and SVG next to each other (``path`` without or with any extension, see
    :func:`write_file`); returns both paths.
    """
    base = os.path.splitext(path)[0]
    for ext in ("png", "svg"):
        buf = io.BytesIO()
        fig.savefig(buf, format=ext)
        write_file(f"{base}.{ext}", buf.getvalue())
    return base + ".png", base + ".svg"


def _save(plt, fig, path):
    """Save a pyplot ``fig`` as PNG and SVG next to each other (:func:`save_figure`) and close it."""
    fig.tight_layout()
    try:
        return save_figure(fig, path)
    finally:
        plt.close(fig)


def load(out_dir):
    """(summary dict, episode columns) of an experiment's output folder.

    Raises
    ------
    FileNotFoundError
        The folder has no ``episodes.parquet`` or no ``summary.json``.
    ValueError
        One of them is damaged or not an approxik result (the message names the file), or it holds no episodes.
    """
    path = os.path.join(out_dir, "episodes.parquet")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"No episodes.parquet in {out_dir}: is it an approxik output folder?")
    try:
        cols = pq.read_table(path).to_pydict()
    except (OSError, ValueError) as exc:  # pyarrow.ArrowInvalid is a ValueError
        raise ValueError(f"{path} is not a readable Parquet file ({str(exc).splitlines()[0][:200]})") from None
    missing = sorted({"space", "run", "episode", "reward", "best_so_far"} - set(cols))
    if missing:
        raise ValueError(f"{path} has no column(s) {missing}: not an approxik episodes table")
    if not cols["reward"]:
        raise ValueError(f"{path} holds no episodes (the experiment stopped before its first episode?)")
    summary_path = os.path.join(out_dir, "summary.json")
    try:
        with open(summary_path) as f:
            summary = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"No summary.json in {out_dir}: is it an approxik output folder?") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{summary_path} is not valid JSON ({exc})") from None
    if not isinstance(summary, dict) or not isinstance(summary.get("options"), dict):
        raise ValueError(f"{summary_path} is not an approxik summary (no 'options')")
    options = summary["options"]
    spaces = options.get("spaces")
    if not isinstance(options.get("problem"), str) or not (isinstance(spaces, list) and spaces
                                                          and all(isinstance(x, str) for x in spaces)):
        raise ValueError(f"{summary_path}: expected options with a problem name and a list of policy spaces")
    overrides = options.get("overrides", {})
    if not isinstance(overrides, dict):
        raise ValueError(f"{summary_path}: expected the options' overrides as a map")
    return summary, cols


def episodes_to_reach(curves, threshold):
    """Per run the first episode (1-based) whose best-so-far reward is >= threshold (inf when never)."""
    out = []
    for c in curves:
        hit = np.nonzero(c >= threshold)[0]
        out.append(float(hit[0] + 1) if len(hit) else np.inf)
    return np.array(out)


def _table_episodes(budget):
    """The episodes a table shows: those of TABLE_EPISODES within ``budget``, and ``budget`` itself."""
    return [e for e in TABLE_EPISODES if e < budget] + [budget]


def _table_cells(curves, episodes, thresholds):
    """Table cells of one space's best-so-far curves (n_runs, n_episodes): mean +- s.e.m. at each of ``episodes``,
    then the median episodes to reach each of ``thresholds`` ("> n_episodes" when the median run never does).
    """
    cells = [f"{np.mean(curves[:, e - 1]):.4g} +- {sem(curves[:, e - 1]):.2g}" for e in episodes]
    for t in thresholds:
        m = np.median(episodes_to_reach(curves, t))
        cells.append(f"{m:.0f}" if np.isfinite(m) else f"> {curves.shape[1]}")
    return cells


def _mean_sem(curves):
    """Mean and s.e.m. over the runs of best-so-far curves (n_runs, n_episodes); s.e.m. 0 for a single run."""
    mean = curves.mean(axis=0)
    err = (curves.std(axis=0, ddof=1) / np.sqrt(len(curves))) if len(curves) > 1 else np.zeros_like(mean)
    return mean, err


def _title(options):
    """The problem, and its robot when it is not the iiwa 14 (e.g. "viapoint on panda")."""
    from .robot import robot_label

    robot = robot_label((options.get("overrides") or {}).get("robot", "iiwa14"))
    return options["problem"] if robot == "iiwa14" else f"{options['problem']} on {robot}"


def report_table(summary, cols, thresholds=None):
    """The Markdown report: mean +- s.e.m. of the best-so-far reward at selected episodes and the median
    episodes to reach each threshold, per space.
    """
    options = summary["options"]
    spaces = options["spaces"]
    budget = min(best_so_far_curves(cols, s).shape[1] for s in spaces)
    episodes = _table_episodes(budget)
    thresholds = list(thresholds or _definition(options["problem"]).thresholds)
    head = ["space"] + [f"episode {e}" for e in episodes] + [f"median episodes to {t:g}" for t in thresholds]
    lines = [f"**{_title(options)}**: mean +- s.e.m. of the best-so-far reward over "
             f"{best_so_far_curves(cols, spaces[0]).shape[0]} runs", "",
             "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for s in spaces:
        row = [s] + _table_cells(best_so_far_curves(cols, s), episodes, thresholds)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def learning_curves_figure(summary, cols):
    """Mean +- s.e.m. of the best-so-far reward vs episodes, one line per space: a matplotlib ``Figure`` (not
    managed by pyplot: a notebook shows it, ``fig.savefig`` writes it).
    """
    from matplotlib.figure import Figure  # here, not at the top: matplotlib takes about a second to import

    problem = summary["options"]["problem"]
    d = _definition(problem)
    (scale, ylim), widen = d.axes, d.widen_ylim
    fig = Figure(figsize=(6.4, 4.2), dpi=120)
    ax = fig.subplots()
    top = -np.inf
    for s in summary["options"]["spaces"]:
        curves = best_so_far_curves(cols, s)
        x = np.arange(1, curves.shape[1] + 1)
        mean, err = _mean_sem(curves)
        color = SPACE_COLORS.get(s)
        ax.plot(x, mean, color=color, label=SPACE_LABELS.get(s, s), lw=1.6)
        ax.fill_between(x, mean - err, mean + err, color=color, alpha=0.25, lw=0)
        top = max(top, float(np.max(mean + err)))
    if scale == "symlog":
        _symlog(ax)
    if ylim is not None:  # the paper's limits, widened where the curves go beyond them
        low = min(ylim[0], ax.get_ylim()[0]) if widen else ylim[0]
        high = max(ylim[1], top * 0.7 if top < 0 else top * 1.3 + 1e-9)
        ax.set_ylim(low, min(high, 0.0) if ylim[1] <= 0 else high)
    ax.set_xlabel("episode")
    ax.set_ylabel("best reward so far")
    n = best_so_far_curves(cols, summary["options"]["spaces"][0]).shape[0]
    ax.set_title(f"{_title(summary['options'])}: mean +- s.e.m. over {n} runs")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    return fig


def plot_learning_curves(summary, cols, path):
    """:func:`learning_curves_figure` saved as PNG and SVG (``path`` without or with any extension); returns
    both paths.
    """
    return save_figure(learning_curves_figure(summary, cols), path)


def report(out_dir, fig_path=None, thresholds=None):
    """Write the learning-curve figure (PNG + SVG) and ``report.md`` for an output folder; returns the paths
    and the Markdown text.
    """
    summary, cols = load(out_dir)
    fig_path = fig_path or os.path.join(out_dir, "learning_curves.png")
    png, svg = plot_learning_curves(summary, cols, fig_path)
    text = report_table(summary, cols, thresholds)
    md = os.path.join(out_dir, "report.md")
    link = os.path.relpath(png, os.path.dirname(os.path.abspath(md)))
    write_file(md, f"# Report\n\n![learning curves]({link})\n\n{text}")
    return png, svg, md, text


def _differences(options):
    """Per folder, the options in which the folders differ, as "key=value" texts (problem overrides flattened)."""
    flat = []
    for o in options:
        f = {k: v for k, v in o.items() if k != "overrides"}
        f.update({f"set {k}": v for k, v in (o.get("overrides") or {}).items()})
        flat.append(f)
    keys = sorted({k for f in flat for k in f})
    differ = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True) for f in flat}) > 1]
    return [", ".join(f"{k}={_shown(k, f.get(k))}" for k in differ) or "-" for f in flat]


def _shown(key, value, limit=60):
    """An option's value as a table shows it: a URDF robot by its file and digest, long values cut."""
    if key == "set robot" and isinstance(value, dict) and "urdf" in value:
        return f"{value.get('file', 'robot.urdf')} (sha256 {str(value.get('sha256', ''))[:12]})"
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def study_table(loaded, thresholds=None):
    """The Markdown comparison of several experiments of one problem (a study): per folder and space, the mean
    +- s.e.m. of the best-so-far reward at the episodes all of them reached and the median episodes to reach each
    threshold, with the options in which the folders differ.

    Parameters
    ----------
    loaded : list of (label, summary, cols)
        The folders' names and what :func:`load` read from them.

    Raises
    ------
    ValueError
        When the folders hold experiments of different problems.
    """
    problems = {summary["options"]["problem"] for _, summary, _ in loaded}
    if len(problems) != 1:
        raise ValueError("Expected output folders of one problem, got " + ", ".join(
            f"{label}: {summary['options']['problem']}" for label, summary, _ in loaded))
    problem = problems.pop()
    curves = {(label, s): best_so_far_curves(cols, s) for label, summary, cols in loaded
              for s in summary["options"]["spaces"]}
    budget = min(c.shape[1] for c in curves.values())
    if budget == 0:
        raise ValueError("An output folder has no episodes of one of its spaces")
    episodes = _table_episodes(budget)
    thresholds = list(thresholds or _definition(problem).thresholds)
    differs = dict(zip([label for label, _, _ in loaded], _differences([summary["options"]
                                                                         for _, summary, _ in loaded])))
    head = (["experiment", "options", "space", "runs"] + [f"episode {e}" for e in episodes]
            + [f"median episodes to {t:g}" for t in thresholds])
    lines = [f"**{problem}**: mean +- s.e.m. of the best-so-far reward over the runs of each experiment", "",
             "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for (label, s), c in curves.items():
        row = [label, differs[label], s, str(c.shape[0])] + _table_cells(c[:, :budget], episodes, thresholds)
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def plot_study(loaded, path):
    """Mean +- s.e.m. of the best-so-far reward vs episodes of several experiments of one problem: a colour per
    experiment, a line style per space; saves PNG and SVG.
    """
    plt = _plt()
    problem = loaded[0][1]["options"]["problem"]
    fig, ax = plt.subplots(figsize=(7.2, 4.6), dpi=120)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = {"joint": "-", "cartesian-approx": "--", "cartesian-exact": ":"}
    magnitudes = []
    for k, (label, summary, cols) in enumerate(loaded):
        for s in summary["options"]["spaces"]:
            curves = best_so_far_curves(cols, s)
            x = np.arange(1, curves.shape[1] + 1)
            mean, err = _mean_sem(curves)
            color = colors[k % len(colors)]
            ax.plot(x, mean, styles.get(s, "-"), color=color, label=f"{label}, {SPACE_LABELS.get(s, s)}", lw=1.4)
            ax.fill_between(x, mean - err, mean + err, color=color, alpha=0.15, lw=0)
            magnitudes += [float(np.min(np.abs(mean))), float(np.max(np.abs(mean)))]
    # the problem's log scale only where the curves span more than a decade (else it shows no tick)
    if _definition(problem).axes[0] == "symlog" and max(magnitudes) > 10 * max(1.0, min(magnitudes)):
        _symlog(ax)
    ax.set_xlabel("episode")
    ax.set_ylabel("best reward so far")
    ax.set_title(f"{problem}: {len(loaded)} experiments")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    return _save(plt, fig, path)


def study_report(out_dirs, fig_path=None, thresholds=None):
    """Compare several output folders of one problem (a study): the figure (PNG + SVG) and ``study.md``, by
    default in the folders' common parent; returns the paths and the Markdown text.
    """
    dirs = [os.path.abspath(d) for d in out_dirs]
    labels = [os.path.basename(d.rstrip(os.sep)) for d in dirs]
    if len(set(labels)) != len(labels):
        labels = [os.path.relpath(d, os.path.commonpath(dirs)) for d in dirs]
    loaded = [(label, *load(d)) for label, d in zip(labels, dirs)]
    text = study_table(loaded, thresholds)
    parent = os.path.commonpath(dirs)
    png, svg = plot_study(loaded, fig_path or os.path.join(parent, "study_learning_curves.png"))
    md = os.path.join(os.path.dirname(os.path.abspath(png)) if fig_path else parent, "study.md")
    link = os.path.relpath(png, os.path.dirname(md))
    write_file(md, f"# Study\n\n![learning curves]({link})\n\n{text}")
    return png, svg, md, text


def plot_surface(problem, weight_index, offsets, rewards, path):
    """Reward vs offset of one weight, one line per space (the paper's figure g); saves PNG and SVG."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for s, r in rewards.items():
        ax.plot(offsets, r, color=SPACE_COLORS.get(s), label=SPACE_LABELS.get(s, s), lw=1.4)
    ax.set_xlabel(f"offset of weight {weight_index}")
    ax.set_ylabel("reward")
    ax.set_title(f"{problem}: reward surface around the best policy")
    if _definition(problem).axes[0] == "symlog":
        _symlog(ax)
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(plt, fig, path)


def plot_compare_ik(name, desired, results, path):
    """Desired vs achieved positions, joint trajectories and per-step errors of several IKs along a path."""
    plt = _plt()
    fig = plt.figure(figsize=(11, 7.5), dpi=110)
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    ax3.plot(*desired[:, :3].T, "k--", lw=1, label="desired")
    for label, r in results.items():
        ax3.plot(*r["poses"][:, :3].T, lw=1.4, label=label)
    ax3.set_title(f"{name}: flange positions [m]")
    ax3.legend(fontsize=7)
    axp = fig.add_subplot(2, 2, 2)
    axr = fig.add_subplot(2, 2, 4)
    for label, r in results.items():
        axp.semilogy(np.maximum(r["position_error"], 1e-9), lw=1.2, label=label)
        axr.semilogy(np.maximum(r["rotation_error"], 1e-9), lw=1.2, label=label)
    axp.set_title("position error [m]")
    axr.set_title("rotation error [rad]")
    axr.set_xlabel("waypoint")
    axp.legend(fontsize=7)
    axj = fig.add_subplot(2, 2, 3)
    styles = ["-", "--", ":"]
    for k, r in enumerate(results.values()):
        axj.plot(r["joints"], styles[k % 3], lw=1.0)
    axj.set_title("joint angles [rad] (" + ", ".join(f"{s} {lbl}" for s, lbl in zip(styles, results)) + ")")
    axj.set_xlabel("waypoint")
    return _save(plt, fig, path)
