"""A live trial's recording on the trial clock, its fault's onset, and whether the host (not the
fail-safe) decided it.

The vehicle stamps truth and transitions with its own clock; it is mapped to ours
(time.monotonic) by the least receive-minus-send offset over the truth samples nearby
(:func:`envelope`: within ~1 ms on loopback), which stays right when the vehicle process
re-anchored its schedule after falling behind. The onset is when the fault took effect: for a
mocap fault the capture time of the first missing frame (the mocap service applies a fault at its
next frame), for a link fault the moment our publisher went down.

The host can decide a trial: on a loaded 2-core machine a vehicle process that falls > 50 ms
behind meets the command timeout in its catch-up burst, a stalled mocap service trips the
mocap-lost flag. A trial that left offboard control before its fault (unless the ground station
itself found it out of control: arena.stages LOST), whose mocap gap did not last the fault's
duration, or whose vehicle process ran more than ``LATE_AT_ONSET`` steps late around the onset,
is :func:`disturbed` and flown again.
"""

from __future__ import annotations

import math

import numpy as np

from arena.campaign import metrics
from arena.campaign.live.plan import Flight, Lane
from arena.campaign.spec import Campaign
from arena.sim import NREC, Rec
from channels.faults import MOCAP_KINDS
from vehicle.phases import OFFBOARD, PHASES, R_MOCAP_LOST, REASONS
from vehicle.rotation import quat_to_euler

FRAME_PERIOD = 1.0 / 200.0
ENVELOPE = 101  # samples (~0.5 s of 200 Hz truth) of the sliding minimum of the clock offset
ONSET_WINDOW = 0.25  # s either side of the onset for the late-step count
# more late steps than this around the onset: the handover met a vehicle loop catching up in
# bursts (commands and updates bunched); such runs give the outliers, runs with 0-3 late steps
# there agree with the simulator (docs/campaigns.md)
LATE_AT_ONSET = 8


def envelope(recv: np.ndarray, t_sent: np.ndarray, width: int = ENVELOPE) -> np.ndarray:
    """Per sample, the smallest receive-minus-send offset within +-width/2 samples: the clock
    offset (ours - the vehicle's) plus the fastest transport nearby."""
    d = np.asarray(recv, float) - np.asarray(t_sent, float)
    if not len(d):
        return d
    h = width // 2
    pad = np.concatenate([np.full(h, np.inf), d, np.full(h, np.inf)])
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1).min(axis=1)


def local_offset(recv: np.ndarray, env: np.ndarray, t_wall: float) -> float:
    """Our clock minus the vehicle's around our time t_wall."""
    if not len(env):
        return 0.0
    j = int(np.clip(np.searchsorted(recv, t_wall), 0, len(env) - 1))
    return float(env[j])


def analyse(c: Campaign, flight: Flight, lane: Lane) -> tuple[metrics.Flown, str]:
    """The lane's trial as measured (metrics.from_recording), and why it is disturbed ("")."""
    tru = np.array(lane.truth, dtype=float).reshape(-1, 12)
    # the trial clock is the vehicle's own clock (its physics), shifted so that 0 is our T0;
    # our events (T0, the onset) are mapped with the local offset around them
    env = envelope(tru[:, 1], tru[:, 0])
    if len(env):
        x = (tru[:, 1] - tru[:, 0] - env) * 1e3
        lane.latency_ms = (float(np.median(x)), float(np.percentile(x, 99)))
    shift = -(flight.T0 - local_offset(tru[:, 1], env, flight.T0))  # vehicle clock -> trial
    trans = sorted(
        (t + shift, PHASES.index(a), PHASES.index(d), REASONS.index(r))
        for (t, a, d, r) in lane.trans
        if a in PHASES and d in PHASES and r in REASONS
    )
    tau_stop = lane.tau_stop
    tau = tru[:, 0] + shift
    keep = (tau >= 0.0) & (tau <= tau_stop + 1e-9)
    tru, tau = tru[keep], tau[keep]
    final = lane.tel[-1][2] if lane.tel and lane.tel[-1][2] >= 0 else 0
    rec = np.full((len(tau), NREC), np.nan)
    rec[:, Rec.t] = tau
    rec[:, Rec.x] = tru[:, 2]
    rec[:, Rec.y] = tru[:, 3] - lane.lane_y
    rec[:, Rec.z] = tru[:, 4]
    rec[:, Rec.vx : Rec.vx + 3] = tru[:, 9:12]
    for j, q in enumerate(tru[:, 5:9]):
        _, rec[j, Rec.theta], rec[j, Rec.phi] = quat_to_euler(*(float(v) for v in q))
    rec[:, Rec.phase] = [metrics.phase_at(trans, x, final) for x in tau]
    tel = np.array(lane.tel, dtype=float).reshape(-1, 12)
    if len(tel) > 1:
        tt = tel[:, 0] + shift
        for col, src, sub in (
            (Rec.x_hat, 3, 0.0), (Rec.y_hat, 4, lane.lane_y), (Rec.z_hat, 5, 0.0),
            (Rec.vx_hat, 6, 0.0), (Rec.vy_hat, 7, 0.0), (Rec.vz_hat, 8, 0.0),
            (Rec.phi_hat, 9, 0.0), (Rec.theta_hat, 10, 0.0),
        ):  # fmt: skip
            rec[:, col] = np.interp(tau, tt, tel[:, src] - sub)
    # the fault's onset: when it took effect
    t_on = math.nan
    f = c.case[lane.trial.case_index].fault
    if not math.isnan(lane.t_inject):
        t_on = lane.t_inject
        if f.kind in MOCAP_KINDS:
            pt = np.array([x for x in lane.poses if x >= lane.t_inject - 0.01] + [math.inf])
            gaps = np.flatnonzero(np.diff(pt) > 2.5 * FRAME_PERIOD)
            if len(gaps) and len(pt) > 1:
                t_on = max(lane.t_inject, float(pt[gaps[0]]) + FRAME_PERIOD)
        t_on = t_on - local_offset(tru[:, 1], env, t_on) + shift
    why = disturbed(f, trans, t_on, tau_stop, lane, flight)
    if len(tel) > 1 and not math.isnan(t_on):
        tt = tel[:, 0] + shift
        w = (tt >= t_on - ONSET_WINDOW) & (tt <= t_on + ONSET_WINDOW)
        lane.late_at_onset = int(tel[w, 11].max() - tel[w, 11].min()) if w.sum() > 1 else 0
        if not why and lane.late_at_onset > LATE_AT_ONSET:
            why = (
                f"the vehicle process ran {lane.late_at_onset} steps late within "
                f"{ONSET_WINDOW:g} s of the onset"
            )
    flown = metrics.from_recording(
        lane.trial, rec, trans, int(final), t_on, tau_stop, lane_y=lane.lane_y
    )
    return flown, why


def disturbed(f, trans, t_on: float, tau_stop: float, lane: Lane, flight: Flight) -> str:
    """Why a trial did not test what it should have ("" if it did): the host, not the fail-safe,
    decided it."""
    end = tau_stop if math.isnan(t_on) else t_on
    early = [x for x in trans if x[1] == OFFBOARD and x[2] != OFFBOARD and -30.0 < x[0] < end]
    if early and lane.lost and early[0][3] == R_MOCAP_LOST:
        early = []  # the ground station's own flag: it found the vehicle out of control
    if early:
        x = early[0]
        return (
            f"left offboard control at {x[0]:.3f} s, before the fault "
            f"({PHASES[x[2]]}, {REASONS[x[3]]})"
        )
    if f is None or f.kind not in MOCAP_KINDS or math.isnan(lane.t_inject):
        return ""
    if math.isnan(t_on) or t_on == lane.t_inject - flight.T0:
        return "no gap in the mocap frames after the fault was injected"
    on_wall = t_on + flight.T0
    held = on_wall + (math.inf if f.duration is None else f.duration) - 0.1
    stop_wall = tau_stop + flight.T0
    back = [x for x in lane.poses if on_wall + 0.005 < x < min(held, stop_wall)]
    if back:
        return f"mocap frames resumed {back[0] - on_wall:.3f} s after the onset (a stall)"
    return ""
