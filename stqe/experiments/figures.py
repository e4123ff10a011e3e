"""The figures of ``stqe report``: Fig. 8/9 (learning curves with CI bands), Fig. 10 (the
stage table as an image), Fig. 11 (κ, K and b̃ of calibrated runs), the critic-bias probe and
the performance profile; each written atomically as a PNG (docs/report.md, "Outputs").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stqe.experiments.formatting import _ci, _num, _verdict_text
from stqe.experiments.runs import ALGO_ORDER, Run, _envs, curve, group_runs
from stqe.fsio import save_figure

FIGURES = {
    "fig8": "fig8_learning_curves.png",
    "fig9": "fig9_learning_curves_zoom.png",
    "fig10": "fig10_stage_table.png",
    "fig11": "fig11_stqe_calibration.png",
    "bias": "bias_probe.png",
    "profile": "performance_profile.png",
    "fig12": "fig12_drop_by_env.png",
}
#: Colours of environments where a figure colours by env (Fig. 11 and 12 with several envs).
ENV_PALETTE = ("#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#e6ab02", "#a6761d")
LINESTYLES = ("-", "--", ":", "-.")
#: Fixed colour per algorithm (runs.ALGO_ORDER) across every figure; other groups take the next.
PALETTE = (
    "#1f77b4",  # sac: blue
    "#ff7f0e",  # redq: orange
    "#2ca02c",  # aqe: green
    "#d62728",  # stqe: red
    "#9467bd",  # tqc: purple
    "#8c564b",  # acc-tqc: brown
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def colour_map(algos: Iterable[str]) -> dict[str, str]:
    """Fixed colours for the known algorithms; the others, sorted, take the next ones."""
    cmap = {a: PALETTE[i] for i, a in enumerate(ALGO_ORDER)}
    extra = sorted({a for a in algos if a not in cmap})
    for i, a in enumerate(extra):
        cmap[a] = PALETTE[(len(ALGO_ORDER) + i) % len(PALETTE)]
    return cmap


# ==================================================================================== figures
def _figure(**kw: Any) -> Any:
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    return Figure(**kw)


def save_png(fig: Any, path: Path) -> Path:
    """Write ``fig`` as PNG atomically (stqe/fsio.py)."""
    return save_figure(fig, path)


def _group_legend_label(algo: str, runs: Sequence[Run]) -> str:
    unfinished = sum(not r.finished for r in runs)
    extra = f", {unfinished} unfinished" if unfinished else ""
    return f"{algo} (n={len(runs)}{extra})"


def _legend_below(ax: Any, ncol: int, offset: float = -0.16) -> None:
    """Legend under the axes (never over the data)."""
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(
            loc="upper center",
            bbox_to_anchor=(0.5, offset),
            ncol=max(1, min(ncol, 3)),
            fontsize=8,
            frameon=False,
        )


def _label_axes(ax: Any, title: str, ylabel: str, ncol: int) -> None:
    """Title, axis labels against env steps, grid and the legend below the axes."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    _legend_below(ax, ncol)


def _plot_band(ax: Any, c: dict[str, Any], colour: str, label: str) -> None:
    """The mean line of a curve and its CI band where the band is defined."""
    ax.plot(c["steps"], c["mean"], color=colour, lw=2, label=label)
    ok = np.isfinite(c["lo"])
    if ok.any():
        ax.fill_between(c["steps"], c["lo"], c["hi"], where=ok, color=colour, alpha=0.2, lw=0)


def zoom_bottom(threshold: float) -> float:
    """Fig. 9's lower y limit for an env: its threshold − max(|threshold|/2, 50), i.e. −300 for
    Pendulum-v1 (−200), 237.5 for CartPole-v1 (475), −150 for Acrobot-v1 (−100)."""
    return threshold - max(abs(threshold) / 2.0, 50.0)


def env_colours(envs: Iterable[str]) -> dict[str, str]:
    """One colour per env (sorted), for figures whose lines are told apart by env."""
    return {e: ENV_PALETTE[i % len(ENV_PALETTE)] for i, e in enumerate(sorted(set(envs)))}


def zoom_from_data(
    groups: dict[tuple[str, str], list[Run]], thresholds: Mapping[str, Mapping[str, Any]]
) -> dict[str, float]:
    """Fig. 9's lower y limit per env: the lower of :func:`zoom_bottom` of its threshold (an env
    with none: the curves alone) and the lowest mean curve (over seeds) after the first third
    of the steps, less 10 % of that curve range: the later part of training fills the panel
    whatever the threshold (Hopper-v5's 3800 alone would leave it nearly empty)."""
    out: dict[str, float] = {}
    for env in _envs(groups):
        value = thresholds.get(env, {}).get("value")
        base = math.inf if value is None else zoom_bottom(float(value))
        late: list[float] = []
        for (_, e), runs in groups.items():
            if e != env:
                continue
            c = curve(runs, "return_mean")
            if c["steps"].size:
                keep = (c["steps"] > c["steps"].max() / 3) & np.isfinite(c["mean"])
                late += [float(v) for v in c["mean"][keep]]
        if late:
            low, high = min(late), max(late)
            base = min(base, low - 0.1 * max(high - low, 1.0))
        out[env] = _nice_floor(base) if math.isfinite(base) else -300.0
    return out


def _nice_floor(x: float) -> float:
    """``x`` rounded down to two significant digits (at least to whole units): 96.39 → 96,
    −5.36 → −6, 1937 → 1900, −300 → −300."""
    step = 10.0 ** max(0, math.floor(math.log10(max(abs(x), 1.0))) - 1)
    return float(math.floor(x / step) * step)


def zoom_title(env: str, low: float, lows: Sequence[float]) -> str:
    """Fig. 9's panel title: its lower y limit, and whether any mean curve dips below it (on
    Hopper-v5 the data rule starts the axis under every curve: nothing is cut)."""
    cut = "early returns below the axis" if min(lows, default=low) < low else "no mean curve cut"
    return f"{env}: y from {low:g} ({cut})"


def fig_learning_curves(
    groups: dict[tuple[str, str], list[Run]],
    cmap: dict[str, str],
    path: Path,
    bottom: Mapping[str, float] | None = None,
    width: int | None = None,
) -> Path:
    """Fig. 8 (and Fig. 9 with ``bottom``, a lower y limit per env): mean eval return vs env
    steps with a 95 % CI band; dotted lines at the stage boundaries (multiples of ``width``)."""
    envs = _envs(groups)
    fig = _figure(figsize=(6.5 * len(envs), 4.8))
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for ax, env in zip(axes, envs, strict=True):
        tops: list[float] = []
        lows: list[float] = []  # each mean curve's lowest point
        last = 0.0
        members = [(a, rs) for (a, e), rs in groups.items() if e == env]
        for algo, runs in members:
            c = curve(runs, "return_mean")
            if not c["steps"].size:
                continue
            _plot_band(ax, c, cmap[algo], _group_legend_label(algo, runs))
            ok = np.isfinite(c["lo"])
            tops.append(float(np.nanmax(np.where(ok, c["hi"], c["mean"]))))
            lows.append(float(np.nanmin(c["mean"])))
            last = max(last, float(c["steps"][-1]))
        if width:
            for b in np.arange(width, last + 1, width):
                ax.axvline(b, color="0.6", lw=0.6, ls=":", zorder=0)
        if bottom is not None:
            low = bottom[env]
            top = max([*tops, low + 50.0])
            ax.set_ylim(low, top + 0.05 * (top - low))
            title = zoom_title(env, low, lows)
        else:
            title = f"{env}: mean over seeds, band = 95 % bootstrap CI"
        _label_axes(ax, title, "evaluation return (deterministic policy)", len(members))
    return save_png(fig, path)


def fig_stage_table(table: dict[str, Any], width: int, path: Path) -> Path:
    """Fig. 10: Table 1 rendered as an image (winner in bold)."""
    envs = list(table)
    heights = [max(1, len(table[e]["stages"])) for e in envs] or [1]
    fig = _figure(
        figsize=(
            2.3 * (max((len(table[e]["algos"]) for e in envs), default=1) + 2),
            0.5 * (sum(heights) + len(heights)) + 0.7 * len(heights),
        )
    )
    ratios = [h + 1 for h in heights]  # + the header row
    axes = fig.subplots(max(1, len(envs)), 1, squeeze=False, height_ratios=ratios)[:, 0]
    fig.subplots_adjust(hspace=0.45)
    for ax, env in zip(axes, envs, strict=False):
        ax.axis("off")
        t = table[env]
        ax.set_title(
            f"{env}: return per stage (a, a+{width:,}]; mean [95 % CI], n", fontsize=9, pad=8
        )
        if not t["stages"]:
            ax.text(0.5, 0.5, "no stage covered completely by any run", ha="center")
            continue
        text: list[list[str]] = []
        bold: list[tuple[int, int] | None] = []
        for row in t["stages"]:
            line: list[str] = []
            for a in t["algos"]:
                s = row["cells"][a]
                line.append(_cell_short(s))
                bold.append((len(text) + 1, len(line) - 1) if row["best"] == a else None)
            line.append(row["best"] or _verdict_text(row["verdict"]))
            text.append(line)
        tab = ax.table(
            cellText=text,
            rowLabels=[r["label"] for r in t["stages"]],
            colLabels=[*t["algos"], "best"],
            bbox=[0.0, 0.0, 1.0, 1.0],  # the table fills its axes and ends below the title
            cellLoc="center",
        )
        tab.auto_set_font_size(False)
        tab.set_fontsize(8)
        for rc in bold:
            if rc is not None:
                cell = tab[rc]
                cell.get_text().set_fontweight("bold")
                cell.set_facecolor("#e8f0fe")
    return save_png(fig, path)


def _step_values(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Value of the step function (x, y), x non-empty, at ``grid``: the last value at or before
    each point, NaN before x's first point and after its last (a run says nothing past where it
    stopped)."""
    idx = np.searchsorted(x, grid, side="right") - 1
    inside = (idx >= 0) & (grid <= x[-1])
    return np.where(inside, y[np.clip(idx, 0, None)], np.nan)


def held_to(x: np.ndarray, y: np.ndarray, reached: float) -> tuple[np.ndarray, np.ndarray]:
    """A calibration column as a step function that holds its last value up to ``reached``, the
    env step its run reached: κ and K stay in force between calibrations and after the last one,
    so a seed whose last calibration was at 49 200 of a 50 000-step run still counts at 50 000
    (without it the mean's last points are those of whichever seed calibrated last)."""
    if x.size and reached > x[-1]:
        return np.append(x, float(reached)), np.append(y, y[-1])
    return x, y


def _calib_series(rs: Sequence[Run], col: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each run's calibration column ``col``, held to the step the run reached (``held_to``)."""
    return [held_to(r.calib["env_step"], r.calib[col], r.reached) for r in rs]


def _on_grid(x_y: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(grid, values): every step any series has, and each series' step value there (NaN
    where the series has not started or has stopped), shape (series, grid)."""
    grid = np.array(sorted({float(s) for x, _ in x_y for s in x}))
    return grid, np.array([_step_values(x, y, grid) for x, y in x_y]).reshape(len(x_y), grid.size)


def _mean_over_reached(
    x_y: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """(grid, mean): at every step any series has, the mean over the series that cover it (as
    Fig. 8's mean is over the seeds that have each evaluation)."""
    grid, vals = _on_grid(x_y)
    return grid, _mean_of(vals)


def _mean_of(vals: np.ndarray) -> np.ndarray:
    """Per grid step the mean over the series that have a value there (NaN where none has)."""
    n = np.isfinite(vals).sum(axis=0)
    return np.where(n > 0, np.nansum(vals, axis=0) / np.maximum(n, 1), np.nan)


def fig_calibration(runs: Sequence[Run], cmap: dict[str, str], path: Path) -> Path | None:
    """Fig. 11: κ, K and b̃ vs env steps for runs with calibration rows (seed thin, mean bold)."""
    calibrated = [r for r in runs if r.calib and r.calib["env_step"].size]
    if not calibrated:
        return None
    groups = group_runs(calibrated)
    many_envs = len(_envs(groups)) > 1
    fig = _figure(figsize=(8, 8.5))
    axes = fig.subplots(3, 1, sharex=True)
    panels = (
        ("knob_after", "κ (continuous drop knob)"),
        ("drop", "K (target values dropped,\ninteger)"),
        ("bias_normalized", "b̃ = (Q̄ − R̄)/ν\n> 0: overestimation"),
    )
    ecol = env_colours(_envs(groups))
    algos = sorted({a for a, _ in groups})
    for (algo, env), rs in groups.items():
        # several envs: colour by env, line style by algorithm (one colour per algorithm
        # would draw every env of it alike)
        colour = ecol[env] if many_envs else cmap[algo]
        ls = LINESTYLES[algos.index(algo) % len(LINESTYLES)] if many_envs else "-"
        label = f"{algo} ({env})" if many_envs else algo
        for ax, (col, _) in zip(axes, panels, strict=True):
            draw = ax.step if col == "drop" else ax.plot
            kw: dict[str, Any] = {"where": "post"} if col == "drop" else {}
            for r in rs:
                draw(
                    r.calib["env_step"], r.calib[col], color=colour, ls=ls, lw=0.7, alpha=0.45, **kw
                )
            grid, mean = _mean_over_reached(_calib_series(rs, col))
            if grid.size:
                label_g = _group_legend_label(label, rs)
                draw(grid, mean, color=colour, ls=ls, lw=2.2, label=label_g, **kw)
    for ax, (_, ylabel) in zip(axes, panels, strict=True):
        ax.set_ylabel(ylabel, fontsize=9)
        ax.grid(alpha=0.3)
    axes[2].axhline(0.0, color="k", lw=0.6)
    axes[0].set_title(
        "Calibrator: κ, K and normalised bias b̃ (bias sign: b = Q̄ − R̄)\n"
        "bold: mean over the seeds that reached each step; thin: each seed",
        fontsize=10,
    )
    axes[2].set_xlabel("environment steps")
    _legend_below(axes[2], min(len(groups), 2), offset=-0.3)
    return save_png(fig, path)


SYMLOG_ABOVE = 3.0  # bias probe: a panel whose |values| pass this goes symlog (linear in ±1)


def needs_symlog(values: Iterable[np.ndarray], above: float = SYMLOG_ABOVE) -> bool:
    """Whether a bias-probe panel needs a symlog y-axis: some finite |value| above ``above``.
    The normalised bias of a useful critic stays within about ±1; one collapsed policy (short
    rollouts, R̄ near 0, a critic still near its old values) reads 30 and, on a linear axis,
    flattens every other curve to a line at 0."""
    return any(bool(np.any(np.abs(v[np.isfinite(v)]) > above)) for v in values)


def fig_bias_probe(
    groups: dict[tuple[str, str], list[Run]], cmap: dict[str, str], path: Path
) -> Path:
    """Critic-bias probe (eval.csv bias_mean) per algorithm, mean over seeds with 95 % CI; a
    panel with values beyond ±``SYMLOG_ABOVE`` on a symlog axis (linear within ±1)."""
    envs = _envs(groups)
    fig = _figure(figsize=(6.5 * len(envs), 4.8))
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    for ax, env in zip(axes, envs, strict=True):
        members = [(a, rs) for (a, e), rs in groups.items() if e == env]
        drawn: list[np.ndarray] = []
        for algo, runs in members:
            c = curve(runs, "bias_mean")
            if not c["steps"].size or not np.isfinite(c["mean"]).any():
                continue
            _plot_band(ax, c, cmap[algo], _group_legend_label(algo, runs))
            drawn += [c["mean"], c["lo"], c["hi"]]
        ax.axhline(0.0, color="k", lw=0.6)
        ylabel = "(Q̄ − R̄) / max(|R̄|, 10)\n> 0: overestimation"
        if needs_symlog(drawn):
            from matplotlib.ticker import FuncFormatter

            ax.set_yscale("symlog", linthresh=1.0)
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))  # 10, not 10¹
            ylabel += "; symlog, linear in ±1"
        _label_axes(
            ax, f"{env}: critic bias probe (stochastic rollouts), 95 % CI", ylabel, len(members)
        )
    return save_png(fig, path)


def fig_profile(data: dict[str, Any], cmap: dict[str, str], path: Path) -> Path:
    """Performance profile: fraction of runs with normalised final return >= τ, one panel per
    group (its line and band in colour, every other group's line thin grey), so bands never
    cover each other."""
    algos = list(data["algos"])
    ncol = min(3, max(1, len(algos)))
    nrow = max(1, math.ceil(len(algos) / ncol))
    fig = _figure(figsize=(4.2 * ncol, 3.4 * nrow + 0.6))
    axes = fig.subplots(nrow, ncol, squeeze=False, sharex=True, sharey=True).ravel()
    taus = np.asarray(data["taus"])
    for ax, algo in zip(axes, algos, strict=False):
        for other in algos:
            if other != algo:
                prof = data["algos"][other]["profile"]
                ax.plot(taus, prof, color="0.7", lw=0.9, drawstyle="steps-post", zorder=1)
        d = data["algos"][algo]
        ax.plot(taus, d["profile"], color=cmap[algo], lw=2.2, drawstyle="steps-post", zorder=3)
        lo, hi = np.asarray(d["ci_low"], float), np.asarray(d["ci_high"], float)
        ok = np.isfinite(lo)
        if ok.any():
            ax.fill_between(
                taus, lo, hi, where=ok, color=cmap[algo], alpha=0.2, lw=0, step="post", zorder=2
            )
        n_env = len(d["envs"])
        ax.set_title(f"{algo} ({n_env} env{'s' if n_env != 1 else ''})", fontsize=10)
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    for ax in axes[len(algos) :]:
        ax.axis("off")
    for ax in axes[(nrow - 1) * ncol :]:
        ax.set_xlabel("τ (final return, min–max\nnormalised per env)", fontsize=9)
    for ax in axes[::ncol]:
        ax.set_ylabel("fraction of runs ≥ τ", fontsize=9)
    fig.suptitle(
        "Performance profile (mean over envs), 95 % stratified bootstrap band; grey: the "
        "other groups",
        fontsize=10,
    )
    return save_png(fig, path)


def _range_band(
    x_y: Sequence[tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(grid, mean, low, high) over the series that reach each grid step: Fig. 12's band is
    the range over seeds (with 3 seeds a bootstrap interval is little more than that)."""
    grid, vals = _on_grid(x_y)
    if not grid.size:
        return grid, grid, grid, grid
    mean = _mean_of(vals)
    reached = np.isfinite(vals).any(axis=0)
    lo, hi = np.full(grid.shape, np.nan), np.full(grid.shape, np.nan)
    lo[reached] = np.nanmin(vals[:, reached], axis=0)
    hi[reached] = np.nanmax(vals[:, reached], axis=0)
    return grid, mean, lo, hi


def fig_drop_by_env(
    groups: dict[tuple[str, str], list[Run]], labels: Sequence[str], path: Path
) -> Path | None:
    """Fig. 12: κ and K of each tuned group in ``labels`` over env steps, one colour per env
    (line style per group), mean over seeds with the range over seeds as a band."""
    chosen = {
        k: [r for r in rs if r.calib and r.calib["env_step"].size]
        for k, rs in groups.items()
        if k[0] in labels
    }
    chosen = {k: rs for k, rs in chosen.items() if rs}
    if not chosen:
        return None
    ecol = env_colours(e for _, e in chosen)
    fig = _figure(figsize=(8, 6.5))
    axes = fig.subplots(2, 1, sharex=True)
    for (label, env), rs in chosen.items():
        ls = LINESTYLES[list(labels).index(label) % len(LINESTYLES)]
        for ax, col in zip(axes, ("knob_after", "drop"), strict=True):
            grid, mean, lo, hi = _range_band(_calib_series(rs, col))
            step = "post" if col == "drop" else None
            ax.plot(
                grid,
                mean,
                color=ecol[env],
                ls=ls,
                lw=2,
                drawstyle="steps-post" if step else "default",
                label=f"{label}, {env} (n={len(rs)})",
            )
            ax.fill_between(grid, lo, hi, color=ecol[env], alpha=0.18, lw=0, step=step)
    axes[0].set_ylabel("κ (continuous drop count)", fontsize=9)
    axes[1].set_ylabel("K (target values dropped)", fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(
        "Drop count of the tuned variants per env: mean over seeds, band = range over seeds",
        fontsize=10,
    )
    axes[1].set_xlabel("environment steps")
    _legend_below(axes[1], len(chosen), offset=-0.25)
    return save_png(fig, path)


def _cell_short(s: dict[str, Any]) -> str:
    if s["n"] == 0:
        return f"— (0/{s['n_seeds']})"
    n = f"n={s['n']}" if s["n"] == s["n_seeds"] else f"n={s['n']}/{s['n_seeds']}"
    return f"{_num(s['mean'])}\n{_ci(s)}, {n}"
