"""DIR/fig5.png: the paper's Fig. 5 redrawn from a campaign.

Top row, one panel per case: every trial's path projected on the x-y plane, coloured by phase
(blue external/offboard control, red emergency hover, green crash landing, grey idle, black motors
off). Rows below, one typical trial per case (the one whose speed after the hover is the case's
median): truth (coloured by phase) and onboard estimate (dashed) of v_x, pitch, and height.
Time is measured from the fault's onset. Only the campaign's own vehicle is drawn ("model").

Drawing takes two steps, so that matplotlib need not wait for the simulation: :func:`picture`
extracts what is drawn from a run (plain arrays, :class:`Picture`), and :func:`layout` plus
:func:`draw` turn it into the figure. :mod:`arena.campaign.figure_process` runs the second step
in a process of its own, started with the command. This module imports neither the simulator nor
numba, so that process starts quickly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vehicle.phases import PHASES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from arena.campaign.runner import Result

PHASE_COLORS = ("tab:blue", "tab:red", "tab:green", "0.6", "black", "tab:cyan")
PHASE_LABELS = (
    "external (offboard)",
    "emergency hover",
    "crash landing",
    "idle",
    "motors off",
    "soft landing",
)
assert len(PHASES) == len(PHASE_COLORS)
SERIES_LABELS = ("v_x (m/s)", "pitch θ (deg)", "z (m)")
TICKS_AHEAD = 8  # tick marks made per axis while the figure waits for its data


@dataclass
class Column:
    """One case's panels: the paths of its trials and its typical trial's time series."""

    title: str  # the top panel's title
    paths: list[np.ndarray]  # per trial, (n, 3): x, y and phase at 50 Hz
    onsets: np.ndarray  # (k, 2): x, y where the fault met each trial
    typical: str  # the time series' title: trial index and outcome
    t: np.ndarray  # s after the typical trial's onset
    phase: np.ndarray  # its phase at each t
    series: list[tuple[np.ndarray, np.ndarray]]  # truth and estimate per SERIES_LABELS


@dataclass
class Picture:
    """Everything one figure shows, as plain arrays."""

    title: str
    columns: list[Column]


def _valid(rec: np.ndarray) -> np.ndarray:
    return rec[~np.isnan(rec[:, 0])].astype(float)


def _typical(rows: list[dict], idx: list[int]) -> int:
    """The trial whose speed after the hover is the median of the case (else the first)."""
    vals = [(rows[i]["speed_after_hover"], i) for i in idx]
    vals = [(v, i) for v, i in vals if not math.isnan(v)]
    if not vals:
        return idx[0]
    vals.sort()
    return vals[(len(vals) - 1) // 2][1]


def profiles_of(r: Result) -> list[str]:
    """The profiles the run flew, in order."""
    return list(dict.fromkeys(t.profile for t in r.trials))


def file_names(profiles: list[str]) -> list[str]:
    """The figure files of a run flown with ``profiles``: fig5.png for the first,
    fig5_<profile>.png for the others."""
    return ["fig5.png"] + [f"fig5_{p}.png" for p in profiles[1:]]


def names(r: Result) -> list[str]:
    """The figure files of a run (:func:`file_names`)."""
    return file_names(profiles_of(r))


def title_of(campaign: str, profile: str, profiles: list[str]) -> str:
    """The figure's title."""
    which = "" if profile == "paper" and len(profiles) == 1 else f", {profile} firmware"
    return f"{campaign}: trajectories under the emergency controller{which} (cf. paper Fig. 5)"


def picture_column(r: Result, rows: list[dict], k: int, title: str) -> Column:
    """A case's column with trial ``k`` of the run (its position in r.trials) as the typical
    trial; no paths yet."""
    from arena.sim import Rec

    d = _valid(r.rec[k])
    t_on = float(r.batch.sim["t_onset"][k])
    return Column(
        title=title,
        paths=[],
        onsets=np.zeros((0, 2)),
        typical=f"trial {rows[k]['trial']} ({rows[k]['outcome']})",
        t=d[:, Rec.t] - (0.0 if math.isnan(t_on) else t_on),
        phase=d[:, Rec.phase],
        series=[
            (d[:, Rec.vx], d[:, Rec.vx_hat]),
            (np.degrees(d[:, Rec.theta]), np.degrees(d[:, Rec.theta_hat])),
            (d[:, Rec.z], d[:, Rec.z_hat]),
        ],
    )


def picture(r: Result, rows: list[dict], profile: str = "paper") -> Picture:
    """What the figure of the campaign's model trials flown with ``profile`` shows."""
    from arena.sim import Rec

    c = r.campaign
    columns = []
    for ci, case in enumerate(c.case):
        idx = [
            i
            for i, t in enumerate(r.trials)
            if t.case_index == ci and t.variant == "model" and t.profile == profile
        ]
        title = f"{case.name}\n{len(idx)} trials, v0 = {case.initial_speed:g} m/s"
        col = picture_column(r, rows, _typical(rows, idx), title)
        # 50 Hz is plenty for a path
        col.paths = [_valid(r.rec[i])[::2][:, [Rec.x, Rec.y, Rec.phase]] for i in idx]
        onset = [i for i in idx if not math.isnan(float(r.batch.sim["t_onset"][i]))]
        col.onsets = np.asarray(r.batch.sim["onset_pos"][onset], dtype=float)[:, :2]
        columns.append(col)
    return Picture(title_of(c.name, profile, profiles_of(r)), columns)


def pictures(r: Result, rows: list[dict]) -> list[tuple[str, Picture]]:
    """Every figure of the run: (file name, picture), fig5.png first."""
    return [(n, picture(r, rows, p)) for n, p in zip(names(r), profiles_of(r), strict=True)]


def _phase_lines(ax, paths, lw: float = 1.2) -> None:
    """One LineCollection for several paths (x, y, phase): each segment takes the colour of the
    phase at its start. A stretch of one phase is one polyline, not one segment per sample."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import to_rgba_array

    rgba = to_rgba_array(PHASE_COLORS)
    lines, colors = [], []
    for x, y, phase in paths:
        if len(x) < 2:
            continue
        pts = np.column_stack([x, y])
        ph = np.clip(phase[:-1].astype(int), 0, len(PHASE_COLORS) - 1)
        starts = np.flatnonzero(np.r_[True, ph[1:] != ph[:-1]])
        ends = np.r_[starts[1:], len(ph)]
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            lines.append(pts[a : b + 1])  # segments a .. b-1 end at point b
            colors.append(rgba[ph[a]])
    if lines:
        ax.add_collection(LineCollection(lines, colors=colors, linewidths=lw))


def layout(ncase: int, columns: range | None = None) -> tuple[Figure, np.ndarray]:
    """The figure of ``ncase`` cases before its data: axes, labels, grid, legend. What does not
    depend on the data is made here, while the simulation runs.

    ``columns``: lay out only these cases' axes (default: all), the others are None. A part
    holding the first column holds the legend and the title too: parts drawn on the same
    canvas size make the figure between them (arena.campaign.figure_process)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    columns = range(ncase) if columns is None else columns
    width = 3.3 * ncase + 0.9
    fig = Figure(figsize=(width, 11.0))
    # fixed margins: constrained layout would cost more than everything else here
    grid = fig.add_gridspec(
        4, ncase, height_ratios=[1.6, 1, 1, 1], left=0.75 / width, right=1 - 0.2 / width,
        top=0.92, bottom=0.08, wspace=0.3, hspace=0.38,
    )  # fmt: skip
    axes = np.full((4, ncase), None, dtype=object)
    for ci in columns:
        for row in range(4):
            axes[row, ci] = ax = fig.add_subplot(grid[row, ci])
            if row == 0:
                ax.set_xlabel("x (m)")
                if ci == 0:
                    ax.set_ylabel("y (m)")
            ax.grid(alpha=0.3)
            if row and ci == 0:
                ax.set_ylabel(SERIES_LABELS[row - 1])
            if row == 3:
                ax.set_xlabel("time after onset (s)")
            ax.xaxis.get_major_ticks(TICKS_AHEAD)
            ax.yaxis.get_major_ticks(TICKS_AHEAD)
    if 0 not in columns:
        return fig, axes
    handles = [Line2D([], [], color=col, lw=2) for col in PHASE_COLORS]
    handles.append(Line2D([], [], color="0.25", ls="--", lw=1))
    fig.legend(
        handles,
        [*PHASE_LABELS, "onboard estimate"],
        loc="lower center",
        ncols=len(handles),
        fontsize=8,
        frameon=False,
    )
    return fig, axes


def draw(
    p: Picture, laid_out: tuple[Figure, np.ndarray] | None = None, columns: range | None = None
) -> Figure:
    """The figure of ``p``, into ``laid_out`` (from :func:`layout`) when given; only the cases
    ``columns`` (default: all), the title with the first."""
    columns = range(len(p.columns)) if columns is None else columns
    fig, axes = laid_out if laid_out is not None else layout(len(p.columns), columns)
    for ci in columns:
        col = p.columns[ci]
        ax = axes[0, ci]
        _phase_lines(ax, [(d[:, 0], d[:, 1], d[:, 2]) for d in col.paths])
        if len(col.onsets):
            ax.plot(
                col.onsets[:, 0], col.onsets[:, 1], "o", ms=3, color="tab:red", zorder=3, ls="none"
            )
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(col.title, fontsize=9)
        for row, (truth, est) in enumerate(col.series, start=1):
            ax = axes[row, ci]
            ax.plot(col.t, est, "--", color="0.25", lw=0.9)
            _phase_lines(ax, [(col.t, truth, col.phase)], lw=1.6)
            ax.autoscale_view()
            ax.axvline(0.0, color="0.5", lw=0.6, ls=":")
            if row == 1:
                ax.set_title(col.typical, fontsize=8)
    if 0 in columns:
        fig.suptitle(p.title)
    return fig


def pixels(fig: Figure, dpi: int = 100) -> np.ndarray:
    """The figure rendered: (height, width, 4) RGBA bytes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba()).copy()


def save_pixels(rgba: np.ndarray, path, dpi: int = 100) -> None:
    """Save rendered pixels as :func:`save` saves the figure (the same PNG bytes)."""
    from matplotlib.image import imsave

    from arena.atomic import atomic_path

    with atomic_path(path) as tmp:
        imsave(
            tmp, rgba, format="png", dpi=dpi, metadata={"Software": None},
            pil_kwargs={"compress_level": 1},
        )  # fmt: skip


def save(fig: Figure, path, dpi: int = 100) -> None:
    """Save atomically (savefig to a temporary path, then os.replace). PNG compression level 1:
    the same pixels as the default level, in a third of the time."""
    from arena.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(
            tmp, format="png", dpi=dpi, metadata={"Software": None},
            pil_kwargs={"compress_level": 1},
        )  # fmt: skip


def write_all(directory, r: Result, rows: list[dict], dpi: int = 100) -> None:
    """Every figure of :func:`names` into ``directory``, drawn in this process."""
    for name, p in pictures(r, rows):
        save(draw(p), Path(directory) / name, dpi)


def write(path, r: Result, rows: list[dict], dpi: int = 100, profile: str = "paper") -> None:
    """Draw one profile's figure in this process and save it atomically."""
    save(draw(picture(r, rows, profile)), path, dpi)
