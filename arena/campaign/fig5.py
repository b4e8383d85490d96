"""DIR/fig5.png: the paper's Fig. 5 redrawn from a campaign.

Top row, one panel per case: every trial's path projected on the x-y plane, coloured by phase
(blue external/offboard control, red emergency hover, green crash landing, grey idle, black motors
off). Rows below, one typical trial per case (the one whose speed after the hover is the case's
median): truth (coloured by phase) and onboard estimate (dashed) of v_x, pitch, and height.
Time is measured from the fault's onset. Only the campaign's own vehicle is drawn ("model").
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba_array
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from arena import sim
from arena.atomic import atomic_path
from arena.campaign.runner import Result
from vehicle.phases import PHASES

PHASE_COLORS = ("tab:blue", "tab:red", "tab:green", "0.6", "black", "tab:cyan")
PHASE_LABELS = (
    "external (offboard)",
    "emergency hover",
    "crash landing",
    "idle",
    "motors off",
    "soft landing",
)
_F = {name: i for i, name in enumerate(sim.REC_FIELDS)}
_RGBA = to_rgba_array(PHASE_COLORS)
assert len(PHASES) == len(PHASE_COLORS)


def _valid(rec: np.ndarray) -> np.ndarray:
    return rec[~np.isnan(rec[:, 0])].astype(float)


def _phase_lines(ax, paths, lw: float = 1.2) -> None:
    """One LineCollection for several paths (x, y, phase): each segment takes the colour of the
    phase at its start."""
    segs, colors = [], []
    for x, y, phase in paths:
        if len(x) < 2:
            continue
        pts = np.column_stack([x, y])
        segs.append(np.stack([pts[:-1], pts[1:]], axis=1))
        colors.append(_RGBA[np.clip(phase[:-1].astype(int), 0, len(PHASE_COLORS) - 1)])
    if segs:
        ax.add_collection(
            LineCollection(np.concatenate(segs), colors=np.concatenate(colors), linewidths=lw)
        )


def _typical(rows: list[dict], idx: list[int]) -> int:
    """The trial whose speed after the hover is the median of the case (else the first)."""
    vals = [(rows[i]["speed_after_hover"], i) for i in idx]
    vals = [(v, i) for v, i in vals if not math.isnan(v)]
    if not vals:
        return idx[0]
    vals.sort()
    return vals[(len(vals) - 1) // 2][1]


def draw(r: Result, rows: list[dict], profile: str = "paper") -> Figure:
    """The trajectories of the campaign's model trials flown with ``profile``."""
    c = r.campaign
    ncase = len(c.case)
    width = 3.3 * ncase + 0.9
    fig = Figure(figsize=(width, 11.0))
    # fixed margins: constrained layout would cost more than everything else here
    axes = fig.subplots(
        4, ncase, squeeze=False,
        gridspec_kw={
            "height_ratios": [1.6, 1, 1, 1], "left": 0.75 / width, "right": 1 - 0.2 / width,
            "top": 0.92, "bottom": 0.08, "wspace": 0.3, "hspace": 0.38,
        },
    )  # fmt: skip
    for ci, case in enumerate(c.case):
        idx = [
            t.index
            for t in r.trials
            if t.case_index == ci and t.variant == "model" and t.profile == profile
        ]
        ax = axes[0, ci]
        paths = []
        for i in idx:
            d = _valid(r.rec[i])[::2]  # 50 Hz is plenty for a path
            paths.append((d[:, _F["x"]], d[:, _F["y"]], d[:, _F["phase"]]))
        _phase_lines(ax, paths)
        onset = [i for i in idx if not math.isnan(float(r.batch.sim["t_onset"][i]))]
        if onset:
            on = r.batch.sim["onset_pos"][onset]
            ax.plot(on[:, 0], on[:, 1], "o", ms=3, color="tab:red", zorder=3, ls="none")
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{case.name}\n{len(idx)} trials, v0 = {case.initial_speed:g} m/s", fontsize=9)
        ax.set_xlabel("x (m)")
        if ci == 0:
            ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)

        k = _typical(rows, idx)
        d = _valid(r.rec[k])
        t_on = float(r.batch.sim["t_onset"][k])
        t = d[:, 0] - (0.0 if math.isnan(t_on) else t_on)
        ph = d[:, _F["phase"]]
        series = (
            ("v_x (m/s)", d[:, _F["vx"]], d[:, _F["vx_hat"]]),
            ("pitch θ (deg)", np.degrees(d[:, _F["theta"]]), np.degrees(d[:, _F["theta_hat"]])),
            ("z (m)", d[:, _F["z"]], d[:, _F["z_hat"]]),
        )
        for row, (label, truth, est) in enumerate(series, start=1):
            ax = axes[row, ci]
            ax.plot(t, est, "--", color="0.25", lw=0.9)
            _phase_lines(ax, [(t, truth, ph)], lw=1.6)
            ax.autoscale_view()
            ax.axvline(0.0, color="0.5", lw=0.6, ls=":")
            ax.grid(alpha=0.3)
            if ci == 0:
                ax.set_ylabel(label)
            if row == 1:
                ax.set_title(f"trial {rows[k]['trial']} ({rows[k]['outcome']})", fontsize=8)
            if row == 3:
                ax.set_xlabel("time after onset (s)")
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
    which = "" if profile == "paper" and len(profiles_of(r)) == 1 else f", {profile} firmware"
    fig.suptitle(f"{c.name}: trajectories under the emergency controller{which} (cf. paper Fig. 5)")
    return fig


def profiles_of(r: Result) -> list[str]:
    """The profiles the run flew, in order."""
    return list(dict.fromkeys(t.profile for t in r.trials))


def names(r: Result) -> list[str]:
    """The figure files of a run: fig5.png for its first profile, fig5_<profile>.png for the
    others."""
    ps = profiles_of(r)
    return ["fig5.png"] + [f"fig5_{p}.png" for p in ps[1:]]


def write_all(directory, r: Result, rows: list[dict], dpi: int = 100) -> None:
    """Every figure of :func:`names` into ``directory``."""
    from pathlib import Path

    for name, profile in zip(names(r), profiles_of(r), strict=True):
        write(Path(directory) / name, r, rows, dpi, profile)


def write(path, r: Result, rows: list[dict], dpi: int = 100, profile: str = "paper") -> None:
    """Draw and save atomically (savefig to a temporary path, then os.replace)."""
    fig = draw(r, rows, profile)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, metadata={"Software": None})
