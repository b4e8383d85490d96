"""The offboard state estimator: position, velocity and attitude of one vehicle from its mocap
frames (Section II-C). A steady-state (alpha-beta) Kalman filter per axis gives velocity; the
attitude is taken from the frame, corrected by the calibrated marker-frame misalignment.

After a gap longer than ``mocap_timeout`` the filter restarts and reports the data good again only
after ``recovery_frames`` frames, so the offboard controller never flies on a stale velocity.

Two frames stamped closer than ``min_frame_dt`` (half the frame interval) update the position
only: their stamps' difference is then mostly clock jitter (a live mocap service's clock map
stepping as a quicker truth delivery comes in), and dividing a frame's worth of motion by it
would read as a velocity many times the vehicle's, enough to judge it out of control. In the
restart window such a frame starts the window again (a fresh clock map steps most, right after a
mocap or router restart), and a repeated stamp is skipped.
"""

from __future__ import annotations

from vehicle.jit import jit
from vehicle.rotation import euler_to_quat, quat_mul, quat_to_euler


@jit
def _restart(os, frame, t_capture: float) -> None:
    """Position from this frame, velocity from the next ones."""
    for i in range(3):
        os.pos[i] = frame[i]
        os.vel[i] = 0.0
        os.p_first[i] = frame[i]
    os.t_first = t_capture
    os.n_frames = 1


@jit
def on_frame(os, op, frame, t_capture: float) -> None:
    """Fold in one mocap frame (x, y, z, qw, qx, qy, qz) captured at t_capture."""
    dt = t_capture - os.t_frame
    if not (dt <= op.mocap_timeout) or os.n_frames == 0:
        _restart(os, frame, t_capture)
    elif os.n_frames <= op.recovery_frames and dt < op.min_frame_dt:
        # in the restart window, a stamp stepped back or closer than half a frame (a fresh clock
        # map's offset falling as quicker truth deliveries come in) would make the two-point
        # velocity of a frame's motion over a fraction of its time: the window starts again
        # here; the same stamp again is the same truth measured twice, with nothing to add
        if dt != 0.0:
            _restart(os, frame, t_capture)
    else:
        os.n_frames += 1
        if os.n_frames <= op.recovery_frames:
            # two-point velocity over the restart window, then hand over to the filter
            span = t_capture - os.t_first
            for i in range(3):
                os.pos[i] = frame[i]
                os.vel[i] = (frame[i] - os.p_first[i]) / span if span > 0 else 0.0
        else:
            a, b = op.alpha, op.beta
            for i in range(3):
                if dt <= 0.0:
                    break
                pred = os.pos[i] + os.vel[i] * dt
                r = frame[i] - pred
                os.pos[i] = pred + a * r
                if dt >= op.min_frame_dt:
                    os.vel[i] += b * r / dt
    os.t_frame = t_capture
    # attitude: undo the calibrated misalignment of the marker frame
    mw, mx, my, mz = euler_to_quat(0.0, op.misalign_theta, op.misalign_phi)
    qw, qx, qy, qz = quat_mul(frame[3], frame[4], frame[5], frame[6], mw, -mx, -my, -mz)
    os.quat[0] = qw
    os.quat[1] = qx
    os.quat[2] = qy
    os.quat[3] = qz
    psi, theta, phi = quat_to_euler(qw, qx, qy, qz)
    os.psi = psi
    os.theta = theta
    os.phi = phi


@jit
def mocap_ok(os, op, t: float) -> bool:
    """True while frames keep arriving and the filter has recovered from the last gap."""
    return os.n_frames > op.recovery_frames and (t - os.t_frame_rx) <= op.mocap_timeout
