"""A campaign's flight recording, DIR/trials.mcap (``arena campaign run … --record``).

The same format and channels as `arena record` (channels.flight_log), one trial per topic
prefix: trial i of campaign C is the arena ``C-<i>`` (its name made a key chunk), vehicle v01,
so its channels are ``arena/C-00012/vehicle/v01/truth`` (true pose and velocity), ``…/estimate``
(the onboard estimate and the phase), ``…/pose`` (foxglove.PoseInFrame) at 200 Hz, and
``…/transition`` at every phase change, on the trial's simulated clock (log time 0 = the start of
its run). ``arena/C-00012/trial`` holds its row's identity and its fault onset is a
``arena/C-00012/fault/<kind>/v01`` event; trials.csv names the prefix in its ``recording``
column.

A live campaign (``--backend zenoh --record``) is recorded as `arena record` records any arena:
every channel of its private arena ``campaign-<hex>``, on the wall clock. Its trials share that
arena, so each gets an ``arena/campaign-<hex>/trial`` message naming the vehicle that flew it
and the span of its flight, and trials.csv's ``recording`` reads
``arena/campaign-<hex>/vehicle/c00v02@12.300..41.850`` (s from the start of the recording).
"""

from __future__ import annotations

import math
import re

import numpy as np

from arena.campaign.runner import Result
from arena.sim import Rec
from channels import faults, keys
from channels import flight_log as fl
from channels import messages as msg
from vehicle.firmware import transitions
from vehicle.phases import PHASES, REASONS
from vehicle.rotation import euler_to_quat

VEHICLE = "v01"


def trial_arena(campaign: str, index: int) -> str:
    """The arena name (one key chunk) of trial ``index`` in the recording."""
    stem = re.sub(r"[^A-Za-z0-9_-]+", "_", campaign).strip("_") or "campaign"
    return f"{stem[:48]}-{index:05d}"


def prefix(campaign: str, index: int) -> str:
    return keys.arena_root(trial_arena(campaign, index))


def write(path, r: Result) -> dict[int, str]:
    """Write DIR/trials.mcap from a run made with ``record=True``; the prefix of every trial."""
    if r.flight is None:
        raise ValueError("the run was not recorded (runner.run(record=True))")
    log = fl.FlightLog(path, flush_every=math.inf)
    out: dict[int, str] = {}
    try:
        for t in r.trials:
            out[t.index] = _trial(log, r, t)
    finally:
        log.close()
    return out


def _trial(log: fl.FlightLog, r: Result, t) -> str:
    arena = trial_arena(r.campaign.name, t.index)
    root = keys.arena_root(arena)
    base = f"{root}/vehicle/{VEHICLE}"
    log.write(
        f"{root}/trial",
        fl.Trial(t.index, t.case, t.trial, t.seed, t.variant, t.profile, root),
        0,
    )
    rows = r.flight[t.index]
    rows = rows[~np.isnan(rows[:, Rec.t])].astype(float)
    for seq, row in enumerate(rows.tolist()):
        ns = int(round(row[Rec.t] * 1e9))
        qw, qx, qy, qz = euler_to_quat(row[Rec.psi], row[Rec.theta], row[Rec.phi])
        x, y, z = row[Rec.x], row[Rec.y], row[Rec.z]
        log.write(
            f"{base}/truth",
            msg.Truth(seq, row[Rec.t], x, y, z, qw, qx, qy, qz, *_clip(row[Rec.vx : Rec.vz + 1])),
            ns,
        )
        log.write(
            f"{base}/estimate",
            fl.Estimate(
                row[Rec.t],
                row[Rec.x_hat],
                row[Rec.y_hat],
                row[Rec.z_hat],
                row[Rec.vx_hat],
                row[Rec.vy_hat],
                row[Rec.vz_hat],
                row[Rec.phi_hat],
                row[Rec.theta_hat],
                row[Rec.psi_hat],
                PHASES[int(row[Rec.phase])],
            ),  # fmt: skip
            ns,
        )
        log.write_pose(f"{base}/pose", ns, x, y, z, qw, qx, qy, qz)
    for tt, a, b, why in transitions(r.batch.fw[t.index]):
        tr = msg.Transition(t=tt, src=PHASES[a], dst=PHASES[b], reason=REASONS[why])
        log.write(f"{base}/transition", tr, int(round(tt * 1e9)))
    t_on = float(r.batch.sim["t_onset"][t.index])
    case = r.campaign.case[t.case_index]
    if not math.isnan(t_on) and case.fault is not None:
        f = case.fault
        kind = f.kind
        ev = faults.Fault(
            id=f"trial-{t.index}",
            kind=kind,
            target=VEHICLE,
            duration=math.inf if f.duration is None else f.duration,
            source="campaign",
            t=t_on,
        )
        log.write(keys.fault(arena, kind, VEHICLE), ev, int(round(t_on * 1e9)))
    return root


def _clip(v) -> list[float]:
    lim = msg.MAX_SPEED
    return [min(max(float(x), -lim), lim) for x in v]


def write_live(path, r) -> dict[int, str]:
    """DIR/trials.mcap of a live run (live.run(record=...)): `arena record`'s file of the
    campaign's arena, every message copied, and a Trial message at the start of each trial's
    flight; where each trial is."""
    src = r.flight_log
    first = min((ns for _, _, ns, _ in fl.read(src)), default=0)
    first = min([first, *(a for _, a, _ in r.spans.values())])  # the file's log-time start
    root = keys.arena_root(r.info["arena"])
    log = fl.FlightLog(path, flush_every=math.inf)
    out: dict[int, str] = {}
    try:
        for topic, schema, ns, data in fl.read(src):
            log.write_raw(topic, schema, data, ns)
        for t in r.trials:
            vid, a, b = r.spans[t.index]
            marker = fl.Trial(t.index, t.case, t.trial, t.seed, t.variant, t.profile, root,
                              vehicle=vid, start_ns=a, end_ns=b)  # fmt: skip
            log.write(f"{root}/trial", marker, a)
            out[t.index] = f"{root}/vehicle/{vid}@{(a - first) / 1e9:.3f}..{(b - first) / 1e9:.3f}"
    finally:
        log.close()
    return out
