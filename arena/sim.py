"""The deterministic lockstep simulator: M vehicles at 800 Hz with mocap, the offboard controller
and both radio channels modelled, on a virtual clock (ARCHITECTURE.md, principles 1-3).

It runs the very functions the live fleet runs (vehicle.firmware, vehicle.plant, mocap.model,
arena.offboard, channels.link); only the transport differs: here messages wait in small per-vehicle
queues until their arrival step. Vehicles are independent, so the batch is split across cores with
``prange`` and each vehicle carries its own random streams: the same seeds give the same bytes
whatever the thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from arena import offboard as ob
from arena.missions import land
from channels.link import LINK, transit
from mocap.model import MOCAP_PARAMS, MOCAP_STATE, measure
from vehicle import firmware, plant
from vehicle.jit import jit
from vehicle.phases import CRASH_LANDING, EMERGENCY_HOVER, IDLE, MOTORS_OFF, OFFBOARD
from vehicle.records import Field, RecordSpec
from vehicle.rng import seed_state
from vehicle.rotation import euler_to_quat, quat_to_euler, quat_to_R

# fault kinds and triggers
NO_FAULT, MOCAP_OUTAGE, OCCLUSION, COMMAND_LOSS, DATA_LOSS = 0, 1, 2, 3, 4
FAULT_KINDS = ("none", "mocap_outage", "occlusion", "command_loss", "data_loss")
AT_TIME, X_CROSSES = 0, 1
TRIGGERS = ("time", "x_crosses")

QUEUE = 16
# recorded columns (every rec_every steps)
REC_FIELDS = (
    "t", "x", "y", "z", "vx", "vy", "vz", "phase",
    "x_hat", "y_hat", "z_hat", "vx_hat", "vy_hat", "vz_hat",
    "theta", "phi", "theta_hat", "phi_hat",
)  # fmt: skip
NREC = len(REC_FIELDS)

SIM = RecordSpec(
    "sim",
    [
        Field("q_cmd", 0.0, shape=(QUEUE, 7), doc="(arrival step, seq, c, p, q, r, mocap_ok)"),
        Field("q_upd", 0.0, shape=(QUEUE, 12), doc="(arrival step, seq, x..psi, stationary)"),
        Field("q_frame", 0.0, shape=(QUEUE, 9), doc="(arrival step, capture t, pose)"),
        Field("fault_kind", 0, "i8"),
        Field("trigger", 0, "i8"),
        Field("trigger_value", 0.0),
        Field("not_before", 0.0, doc="earliest fault onset, s"),
        Field("duration", math.inf, doc="fault duration, s (inf: never clears)"),
        Field("corrupt_theta", 0.0, doc="added to theta_hat at onset, rad"),
        Field("corrupt_vx", 0.0, doc="added to v_hat_x at onset, m/s"),
        Field("fault_on", False, "?"),
        Field("t_onset", math.nan),
        Field("onset_pos", 0.0, shape=(3,)),
        Field("onset_speed", math.nan),
        Field("speed_after_hover", math.nan),
        Field("max_drift", 0.0),
        Field("phase_time", 0.0, shape=(5,)),
        Field("data_silence", 0.5, doc="s without telemetry before the ground station lands"),
        Field("t_data_down", math.nan, doc="since when the data channel is down"),
        Field("landing_ordered", False, "?", doc="the ground station is landing the vehicle"),
        Field("t_end", 10.0, doc="stop time, s"),
        Field("t_after", 1.0, doc="keep running this long after landing, s"),
        Field("done", False, "?"),
        Field("t_done", math.nan),
        Field("k", 0, "i8", doc="next step index"),
    ],
)


@dataclass
class Batch:
    """All records of M simulated vehicles (each field an array with leading axis M)."""

    ps: np.ndarray
    pp: np.ndarray
    fw: np.ndarray
    fp: np.ndarray
    ms: np.ndarray
    mp: np.ndarray
    os: np.ndarray
    op: np.ndarray
    mission: np.ndarray
    link_cmd: np.ndarray
    link_data: np.ndarray
    link_mocap: np.ndarray
    sim: np.ndarray

    @property
    def m(self) -> int:
        return len(self.ps)


def new_batch(m: int, seeds: np.ndarray | int = 0) -> Batch:
    """M vehicles hovering at 1 m under offboard control, every parameter at its default.

    Callers then edit fields (error model, mission, faults) before :func:`prepare`.
    """
    seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), (m,))
    b = Batch(
        ps=plant.hover_state(m, 1.0),
        pp=plant.PLANT_PARAMS.new(m),
        fw=firmware.FIRMWARE_STATE.new(m),
        fp=firmware.FIRMWARE_PARAMS.new(m),
        ms=MOCAP_STATE.new(m),
        mp=MOCAP_PARAMS.new(m),
        os=ob.OFFBOARD_STATE.new(m),
        op=ob.OFFBOARD_PARAMS.new(m),
        mission=ob.MISSION.new(m),
        link_cmd=LINK.new(m, delay=0.005),
        link_data=LINK.new(m, delay=0.01625),
        link_mocap=LINK.new(m, delay=0.010),
        sim=SIM.new(m),
    )
    for i, s in enumerate(seeds):
        b.ps["rng"][i] = seed_state(int(s), 1)
        b.ms["rng"][i] = seed_state(int(s), 2)
        b.link_cmd["rng"][i] = seed_state(int(s), 3)
        b.link_data["rng"][i] = seed_state(int(s), 4)
        b.link_mocap["rng"][i] = seed_state(int(s), 5)
    b.fw["phase"] = OFFBOARD
    b.fw["poweron_cal_done"] = True
    b.fp["auto_calibrate"] = False
    for q in ("q_cmd", "q_upd", "q_frame"):
        b.sim[q][:, :, 0] = -1.0
    return b


def prepare(b: Batch) -> None:
    """Put every vehicle in steady flight: at its mission's start, moving at the mission velocity
    with the trim attitude that balances drag, and every loop already where it settles, so a
    trial's fault meets the vehicle as it would after a long flight, not in a start transient:

    - the rotors give equal thrusts, plus the differential that holds off the rotor-drag moment
      (hub_height); the motor commands divide out the true thrust factors and the inflow;
    - the rate estimate (17)-(18) carries its steady offset: the residual gyro bias plus
      lambda / (1 - lambda) dt l_model / I, the model moment it credits at every step;
    - the command (c, p, q, r) is what the firmware's rate loop (26) needs to produce l_model, and
      the ground station's attitude error is the one that commands those rates;
    - the offboard integrators hold what the feed-forward misses (inflow, drag-model mismatch),
      and the vehicle flies ahead of the reference by what the mocap latency hides, so that the
      ground station's (delayed) estimate is on it.
    """
    for i in range(b.m):
        mi, pp, fw, fp, os, op = b.mission[i], b.pp[i], b.fw[i], b.fp[i], b.os[i], b.op[i]
        v = np.array(mi["v"], dtype=float)
        p0 = np.array(mi["p0"], dtype=float)  # where the ground station sees it
        # the newest frame is on average this old when the ground station uses it: the latency,
        # half its jitter and half a frame period
        lm = b.link_mocap[i]
        lag = float(lm["delay"]) + 0.5 * float(lm["jitter"]) + 0.5 / float(b.mp["rate_hz"][i])
        x0 = p0 + v * lag  # where it is
        theta, phi, c, inflow, (ub, vb) = _trim(pp, v)
        m, arm = float(pp["m_B"]), float(pp["l"])
        # rotor thrusts: the hub moment of rotor drag, h m (-k ub) about y and -h m (-k vb) about
        # x (vehicle.plant), is held off by l (f3 - f1) and l (f2 - f4)
        lever = float(pp["hub_height"]) * m * float(pp["rotor_drag"]) / arm
        d13, d24 = lever * ub, -lever * vb
        f = m * c / 4.0 + np.array([-d13, d24, d13, -d24]) / 2.0
        gamma = np.asarray(pp["gamma"], dtype=float)
        f_c = f / (gamma * inflow)  # what the firmware commands for the rotors to give f
        want = np.asarray(fw["gamma_hat"], dtype=float) * f_c  # what it believes they give
        c_cmd = float(want.sum()) / float(fp["m_B"])
        l_model = np.array(
            [
                float(fp["l"]) * (want[1] - want[3]),
                float(fp["l"]) * (want[2] - want[0]),
                float(fp["kappa"]) * (want[0] - want[1] + want[2] - want[3]),
            ]
        )
        inertia = np.array([fp["I_xx"], fp["I_yy"], fp["I_zz"]], dtype=float)
        lam, dt = float(fp["lambda_"]), float(fp["dt"])
        bias_left = np.asarray(pp["gyro_bias"], dtype=float) - np.asarray(fw["gyro_bias_hat"])
        rate_hat = bias_left + lam / (1.0 - lam) * dt * l_model / inertia  # (17)-(18) settled
        gains = np.array([fp["k_q"], fp["k_q"], fp["k_r"]], dtype=float)
        rate_cmd = rate_hat + l_model / (inertia * gains)  # (26) at rest: I k (w^c - w_hat) = l
        # the ground station commands rates -k e_R; e_R = -delta for R_d = R exp(delta^)
        delta = rate_cmd / np.array([op["k_att"], op["k_att"], op["k_yaw"]], dtype=float)
        qw, qx, qy, qz = euler_to_quat(-float(delta[2]), theta, phi)  # R_d keeps the mission yaw

        b.ps["pos"][i] = x0
        b.ps["vel"][i] = v
        b.ps["quat"][i] = (qw, qx, qy, qz)
        b.ps["f"][i] = f
        fw["theta_hat"], fw["phi_hat"], fw["psi_hat"] = theta, phi, -float(delta[2])
        fw["rate_hat"] = rate_hat
        fw["f_cmd"] = f_c
        fw["l_model"] = l_model
        fw["c_model"] = c_cmd
        fw["v_hat"] = v
        fw["pos_hat"] = x0
        fw["t_update"] = 0.0
        fw["t_cmd"] = 0.0
        fw["cmd_c"] = c_cmd
        fw["cmd_p"], fw["cmd_q"], fw["cmd_r"] = rate_cmd
        fw["cmd_mocap_ok"] = True
        fw["z_meas"] = x0[2]
        os["pos"], os["vel"] = p0, v
        os["quat"] = (qw, qx, qy, qz)
        os["theta"], os["phi"], os["psi"] = theta, phi, -float(delta[2])
        os["n_frames"] = 1000
        os["t_frame"] = -lag  # its last frame was captured lag ago, at p0
        os["t_frame_rx"] = 0.0
        os["last_c"] = c_cmd
        # integrators: at zero tracking error the controller's thrust vector must be c_cmd along
        # the current b3 and point along the desired b3_d = R exp(delta^) e3 = b3 + R (dy, -dx, 0)
        R = np.empty((3, 3))
        quat_to_R(qw, qx, qy, qz, R)
        b3d = R[:, 2] + R[:, 0] * delta[1] - R[:, 1] * delta[0]
        b3d /= np.linalg.norm(b3d)
        acc = b3d * c_cmd / float(b3d @ R[:, 2])
        ff = float(op["drag_lin"]) * v + float(op["drag_quad"]) * v * np.abs(v)
        need = acc - ff - np.array([0.0, 0.0, float(op["g"])])
        ki = np.asarray(op["ki"], dtype=float)
        lim = float(op["i_limit"])
        os["integral"] = np.clip(np.where(ki > 0, need / np.where(ki > 0, ki, 1.0), 0.0), -lim, lim)


def _trim(pp, v: np.ndarray) -> tuple[float, float, float, float, tuple[float, float]]:
    """Pitch, roll, produced c, the inflow thrust factor and the body-frame airspeed (u, v) for
    unaccelerated flight at v (yaw 0)."""
    g = float(pp["g"])
    theta = phi = 0.0
    c = g
    inflow = 1.0
    ub = vb = 0.0
    for _ in range(50):
        # airspeed in the body frame at this attitude (yaw = 0)
        cth, sth, cph, sph = math.cos(theta), math.sin(theta), math.cos(phi), math.sin(phi)
        R = np.array([[cth, sth * sph, sth * cph], [0.0, cph, -sph], [-sth, cth * sph, cth * cph]])
        a = v - np.array(pp["wind"], dtype=float)
        ub, vb, wb = R.T @ a
        d = np.array(
            [
                -pp["rotor_drag"] * ub - pp["frame_drag_xy"] * ub * abs(ub),
                -pp["rotor_drag"] * vb - pp["frame_drag_xy"] * vb * abs(vb),
                -pp["rotor_drag_z"] * wb - pp["frame_drag_z"] * wb * abs(wb),
            ]
        )
        need = -(R @ d) + np.array([0.0, 0.0, g])  # thrust vector that cancels drag and gravity
        c = float(np.linalg.norm(need))
        theta = math.atan2(need[0], math.hypot(need[1], need[2]))
        phi = math.atan2(-need[1], need[2])
        inflow = min(1.5, max(0.5, 1.0 - float(pp["inflow_gain"]) * wb))
    return theta, phi, c, inflow, (float(ub), float(vb))


def recording(b: Batch, t_end: float, rec_every: int) -> np.ndarray:
    """An empty (NaN) recording buffer (M, n, NREC) for a run to t_end sampled every rec_every."""
    n_steps = int(round(t_end / float(b.fp["dt"][0])))
    n_rec = n_steps // rec_every + 1 if rec_every > 0 else 1
    return np.full((b.m, n_rec, NREC), np.nan, dtype=np.float32)


def advance(b: Batch, until_step: int, rec_every: int = 0, rec: np.ndarray | None = None) -> None:
    """Step every vehicle from where it stands to step index ``until_step`` (or until done).

    Resumable: calling it in chunks gives the same bytes as one call, since each vehicle carries
    its own step index and random streams. ``rec`` comes from :func:`recording`.
    """
    if rec is None:
        rec = np.full((b.m, 1, NREC), np.nan, dtype=np.float32)
        rec_every = 0
    _run(
        b.ps, b.pp, b.fw, b.fp, b.ms, b.mp, b.os, b.op, b.mission,
        b.link_cmd, b.link_data, b.link_mocap, b.sim, until_step, rec_every, rec,
    )  # fmt: skip


def run(b: Batch, t_end: float, rec_every: int = 0) -> np.ndarray:
    """Step every vehicle to t_end (or until done); return the recording (M, n, NREC)."""
    b.sim["t_end"] = t_end
    rec = recording(b, t_end, rec_every)
    advance(b, int(round(t_end / float(b.fp["dt"][0]))), rec_every, rec)
    return rec if rec_every > 0 else rec[:, :0]


@jit(parallel=True)
def _run(ps, pp, fw, fp, ms, mp, os, op, mission, lc, ld, lm, sim, n_steps, rec_every, rec):
    for i in nb.prange(ps.shape[0]):
        _run_one(
            ps[i], pp[i], fw[i], fp[i], ms[i], mp[i], os[i], op[i], mission[i],
            lc[i], ld[i], lm[i], sim[i], n_steps, rec_every, rec[i],
        )  # fmt: skip


@jit
def _run_one(ps, pp, fw, fp, ms, mp, os, op, mi, lc, ld, lm, sm, n_steps, rec_every, rec):
    dt = fp.dt
    frame = np.empty(7)
    upd = np.empty(10)
    cmd = np.empty(5)
    mocap_period = max(1, int(round(1.0 / (mp.rate_hz * dt))))
    k = sm.k
    while k < n_steps and not sm.done:
        t = k * dt
        _faults(ps, fw, ms, lc, ld, sm, t)
        _data_channel_watch(os, mi, ld, sm, t)
        # motion capture frame grab, then its trip to the ground station
        if k % mocap_period == 0 and measure(ms, mp, ps.pos, ps.quat, frame):
            d = transit(lm)
            if d >= 0.0:
                row = _slot(sm.q_frame)
                row[0] = k + round(d / dt)
                row[1] = t
                for j in range(7):
                    row[2 + j] = frame[j]
        # the ground station: frames in, updates and commands out
        for j in range(QUEUE):
            row = sm.q_frame[j]
            if row[0] >= 0 and row[0] <= k:
                for c in range(7):
                    frame[c] = row[2 + c]
                row[0] = -1.0
                if ob.frame_received(os, op, frame, row[1], t, upd):
                    d = transit(ld)
                    if d >= 0.0:
                        u = _slot(sm.q_upd)
                        u[0] = k + round(d / dt)
                        u[1] = os.upd_seq
                        for c in range(10):
                            u[2 + c] = upd[c]
        if ob.command_due(os, op, mi, t, cmd):
            d = transit(lc)
            if d >= 0.0:
                u = _slot(sm.q_cmd)
                u[0] = k + round(d / dt)
                u[1] = os.cmd_seq
                for c in range(5):
                    u[2 + c] = cmd[c]
        # the vehicle: messages in, one firmware step, one plant step
        for j in range(QUEUE):
            u = sm.q_cmd[j]
            if u[0] >= 0 and u[0] <= k:
                firmware.receive_command(fw, fp, int(u[1]), u[2], u[3], u[4], u[5], u[6] > 0.5, t)
                u[0] = -1.0
            u = sm.q_upd[j]
            if u[0] >= 0 and u[0] <= k:
                firmware.receive_update(
                    fw, fp, int(u[1]), u[2], u[3], u[4], u[5], u[6], u[7], u[8], u[9], u[10],
                    u[11] > 0.5, t,
                )  # fmt: skip
                u[0] = -1.0
        before = fw.phase
        firmware.step(fw, fp, ps.gyro, t)
        plant.step(ps, pp, fw.f_cmd, t, dt)
        _metrics(ps, fw, sm, before, t, dt)
        if rec_every > 0 and k % rec_every == 0:
            _record(rec[k // rec_every], ps, fw, t)
        k += 1
    sm.k = k


@jit
def _slot(q):
    """A free row of a queue (the oldest is overwritten if all are in flight)."""
    best = 0
    for j in range(q.shape[0]):
        if q[j, 0] < 0:
            return q[j]
        if q[j, 0] < q[best, 0]:
            best = j
    return q[best]


@jit
def _faults(ps, fw, ms, lc, ld, sm, t: float) -> None:
    if sm.fault_kind == NO_FAULT:
        return
    if not sm.fault_on and math.isnan(sm.t_onset):
        fire = t >= sm.not_before and (
            (sm.trigger == AT_TIME and t >= sm.trigger_value)
            or (sm.trigger == X_CROSSES and ps.pos[0] >= sm.trigger_value)
        )
        if fire:
            sm.fault_on = True
            sm.t_onset = t
            for j in range(3):
                sm.onset_pos[j] = ps.pos[j]
            sm.onset_speed = math.sqrt(ps.vel[0] ** 2 + ps.vel[1] ** 2 + ps.vel[2] ** 2)
            if sm.corrupt_theta != 0.0 or sm.corrupt_vx != 0.0:
                # a bad estimate at onset: drop updates still in flight, which would repair it
                # before the entry gate looks at it
                fw.theta_hat += sm.corrupt_theta
                fw.v_hat[0] += sm.corrupt_vx
                for j in range(QUEUE):
                    sm.q_upd[j, 0] = -1.0
            _set_fault(ms, lc, ld, sm.fault_kind, True)
    elif sm.fault_on and t - sm.t_onset >= sm.duration:
        sm.fault_on = False
        _set_fault(ms, lc, ld, sm.fault_kind, False)


@jit
def _data_channel_watch(os, mi, ld, sm, t: float) -> None:
    """The ground station hears the vehicle over the duplex data channel; silence for
    ``data_silence`` means that channel failed, and it lands the vehicle (Section III)."""
    if not ld.down:
        sm.t_data_down = math.nan
        return
    if math.isnan(sm.t_data_down):
        sm.t_data_down = t
    if not sm.landing_ordered and t - sm.t_data_down >= sm.data_silence:
        sm.landing_ordered = True
        land(mi, os.pos[0], os.pos[1], os.pos[2], t, 0.5)


@jit
def _set_fault(ms, lc, ld, kind: int, on: bool) -> None:
    if kind == MOCAP_OUTAGE:
        ms.outage = on
    elif kind == OCCLUSION:
        ms.visible = not on
    elif kind == COMMAND_LOSS:
        lc.down = on
    elif kind == DATA_LOSS:
        ld.down = on


@jit
def _metrics(ps, fw, sm, before: int, t: float, dt: float) -> None:
    if math.isnan(sm.t_onset):
        if t + dt >= sm.t_end:
            sm.done = True
        return
    sm.phase_time[fw.phase] += dt
    dx = ps.pos[0] - sm.onset_pos[0]
    dy = ps.pos[1] - sm.onset_pos[1]
    sm.max_drift = max(sm.max_drift, math.sqrt(dx * dx + dy * dy))
    if before == EMERGENCY_HOVER and fw.phase == CRASH_LANDING and not ps.impacted:
        sm.speed_after_hover = math.sqrt(ps.vel[0] ** 2 + ps.vel[1] ** 2 + ps.vel[2] ** 2)
    resting = ps.on_floor and (fw.phase == IDLE or fw.phase == MOTORS_OFF)
    if resting and math.isnan(sm.t_done):
        sm.t_done = t
    if not resting:
        sm.t_done = math.nan
    if (not math.isnan(sm.t_done) and t - sm.t_done >= sm.t_after) or t + dt >= sm.t_end:
        sm.done = True


@jit
def _record(r, ps, fw, t: float) -> None:
    r[0] = t
    r[1] = ps.pos[0]
    r[2] = ps.pos[1]
    r[3] = ps.pos[2]
    r[4] = ps.vel[0]
    r[5] = ps.vel[1]
    r[6] = ps.vel[2]
    r[7] = fw.phase
    r[8] = fw.pos_hat[0]
    r[9] = fw.pos_hat[1]
    r[10] = fw.pos_hat[2]
    c, s = math.cos(fw.psi_hat), math.sin(fw.psi_hat)
    r[11] = c * fw.v_hat[0] - s * fw.v_hat[1]
    r[12] = s * fw.v_hat[0] + c * fw.v_hat[1]
    r[13] = fw.v_hat[2]
    _, r[14], r[15] = quat_to_euler(ps.quat[0], ps.quat[1], ps.quat[2], ps.quat[3])
    r[16] = fw.theta_hat
    r[17] = fw.phi_hat
