"""The switching logic of Fig. 4 (Sec. IV-C), driven with synthetic time through firmware.step,
receive_command and receive_update (no plant: the gyro reads zero, so the estimate holds what
the updates set).

Each row of TABLE is a script of segments (how long; whether commands arrive at ~60 Hz and with
which "mocap ok" flag; whether 10 Hz updates arrive and what they say) and the complete list of
transitions it must produce, each with the time its condition first holds. The supervisor runs
once per 1.25 ms step, so a transition is logged at the first step at or after that time:
tolerance [t, t + dt] (plus 1e-9 s for k * dt rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from vehicle import firmware
from vehicle import hummingbird as hb
from vehicle.config import Firmware, firmware_fields
from vehicle.phases import (
    CRASH_LANDING,
    EMERGENCY_HOVER,
    IDLE,
    MOTORS_OFF,
    OFFBOARD,
    PHASES,
    R_CAUSE_CLEARED,
    R_CMD_TIMEOUT,
    R_GATE_ANGLE,
    R_GATE_SPEED,
    R_GATE_UPDATE_AGE,
    R_HOVER_ELAPSED,
    R_LANDING_ELAPSED,
    R_LANDING_TIMEOUT,
    R_MOCAP_LOST,
    R_NOT_FLYING,
    REASONS,
    SOFT_LANDING,
)

DT = hb.DT
CMD_PERIOD = 1.0 / 60.0
UPD_PERIOD = 0.1
H = 1.8  # m, height the updates report
LAND = math.sqrt(2 * H / hb.CRASH_LANDING_ACCEL)  # s, crash-landing duration from H


@dataclass
class Seg:
    """``duration`` s of: commands (None: none arrive; else their mocap_ok flag) with thrust c,
    and updates (if ``upd``) carrying ``state`` (x, y, z, vx, vy, vz, phi, theta, psi)."""

    duration: float
    cmd: bool | None = True
    c: float = hb.G
    upd: bool = True
    state: dict = field(default_factory=dict)
    accel: tuple = (0.0, 0.0, hb.G)  # the accelerometer of a vehicle held level (aided only)


class Driver:
    def __init__(self, **params):
        self.fw, self.fp = firmware.new(1, flying=True, **params)
        self.k = 0
        self.cmd_seq = self.upd_seq = 0
        self.t_next_cmd = self.t_next_upd = 0.0
        self.cmd_times = []  # when each command arrived
        self.starts = []  # start time of each segment
        self.motors = []  # (t, phase, all rotors off)

    @property
    def t(self) -> float:
        return self.k * DT

    def run(self, segs):
        for s in segs:
            self.starts.append(self.t)
            t_end = self.t + s.duration
            self.t_next_cmd = self.t_next_upd = self.t
            while self.t < t_end - 1e-12:
                self._step(s)
        return self

    def _step(self, s: Seg):
        fw, fp, t = self.fw[0], self.fp[0], self.t
        if s.cmd is not None and t >= self.t_next_cmd - 1e-12:
            self.cmd_seq += 1
            assert firmware.receive_command(fw, fp, self.cmd_seq, s.c, 0.0, 0.0, 0.0, s.cmd, t)
            self.cmd_times.append(t)
            self.t_next_cmd += CMD_PERIOD
        if s.upd and t >= self.t_next_upd - 1e-12:
            st = {"x": 0.0, "y": 0.0, "z": H, "vx": 0.0, "vy": 0.0, "vz": 0.0}
            st.update({"phi": 0.0, "theta": 0.0, "psi": 0.0}, **s.state)
            self.upd_seq += 1
            names = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi")
            args = [st[n] for n in names]
            assert firmware.receive_update(fw, fp, self.upd_seq, *args, False, t)
            self.t_next_upd += UPD_PERIOD
        firmware.step(fw, fp, np.zeros(3), np.array(s.accel), t)
        self.motors.append((t, int(fw["phase"]), bool(np.all(self.fw["f_cmd"][0] == 0.0))))
        self.k += 1


# expected transitions: (when, from, to, reason); `when` is a function of the driver, so that
# times can refer to segment starts (d.starts[i]); TIMEOUT: 50 ms after the last command
S = lambda i, dt=0.0: lambda d: d.starts[i] + dt  # noqa: E731
TIMEOUT = None
FLY = Seg(0.5)  # normal flight first: commands with mocap ok, updates
DEG = math.pi / 180

TABLE = {
    "offboard->emergency_hover on command timeout": (
        [FLY, Seg(0.5, cmd=None)],
        # last command at 0.5 - 1/60 or later; fires once t - t_cmd > 50 ms
        [(TIMEOUT, OFFBOARD, EMERGENCY_HOVER, R_CMD_TIMEOUT)],
    ),
    "offboard->emergency_hover on mocap-lost flag": (
        [FLY, Seg(0.5, cmd=False, upd=False)],
        [(S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST)],
    ),
    "offboard->motors_off: update age >= 2 s": (
        [Seg(0.01), Seg(2.0, upd=False), Seg(0.2, cmd=False, upd=False)],
        [(S(2), OFFBOARD, MOTORS_OFF, R_GATE_UPDATE_AGE)],
    ),
    "offboard->emergency_hover: update age 1.9 s passes the gate": (
        [Seg(0.01), Seg(1.9, upd=False), Seg(0.2, cmd=False, upd=False)],
        [(S(2), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST)],
    ),
    "offboard->motors_off: |theta| >= 60 deg": (
        [Seg(0.05, state={"theta": -60.5 * DEG}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, MOTORS_OFF, R_GATE_ANGLE)],
    ),
    "offboard->motors_off: |phi| >= 60 deg": (
        [Seg(0.05, state={"phi": 60.5 * DEG}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, MOTORS_OFF, R_GATE_ANGLE)],
    ),
    "offboard->emergency_hover: 59 deg passes the gate": (
        [Seg(0.05, state={"theta": 59 * DEG}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST)],
    ),
    "offboard->motors_off: speed >= 10 m/s": (
        [Seg(0.05, state={"vx": 10.0}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, MOTORS_OFF, R_GATE_SPEED)],
    ),
    "offboard->motors_off: speed is the norm (6, -8, 0) m/s": (
        [Seg(0.05, state={"vx": 6.0, "vy": -8.0}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, MOTORS_OFF, R_GATE_SPEED)],
    ),
    "offboard->emergency_hover: 9.9 m/s passes the gate": (
        [Seg(0.05, state={"vx": 9.9}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST)],
    ),
    "emergency_hover->crash_landing after 2 s, ->idle after sqrt(2 h / 1)": (
        [FLY, Seg(2.0 + LAND + 0.5, cmd=False, upd=False)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(1, 2.0), EMERGENCY_HOVER, CRASH_LANDING, R_HOVER_ELAPSED),
            (S(1, 2.0 + LAND), CRASH_LANDING, IDLE, R_LANDING_ELAPSED),
        ],
    ),
    "emergency_hover->offboard when the mocap flag clears": (
        [FLY, Seg(1.0, cmd=False, upd=False), Seg(0.2)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(2), EMERGENCY_HOVER, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "emergency_hover->offboard when commands return": (
        [FLY, Seg(1.0, cmd=None), Seg(0.2)],
        [
            (TIMEOUT, OFFBOARD, EMERGENCY_HOVER, R_CMD_TIMEOUT),
            (S(2), EMERGENCY_HOVER, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "crash_landing->offboard when the cause clears": (
        [FLY, Seg(2.5, cmd=False, upd=False), Seg(0.2)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(1, 2.0), EMERGENCY_HOVER, CRASH_LANDING, R_HOVER_ELAPSED),
            (S(2), CRASH_LANDING, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "idle->offboard when the cause clears": (
        [FLY, Seg(2.0 + LAND + 0.3, cmd=False, upd=False), Seg(0.2)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(1, 2.0), EMERGENCY_HOVER, CRASH_LANDING, R_HOVER_ELAPSED),
            (S(1, 2.0 + LAND), CRASH_LANDING, IDLE, R_LANDING_ELAPSED),
            (S(2), IDLE, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "motors_off->offboard when the cause clears": (
        [Seg(0.05, state={"vx": 12.0}), Seg(0.5, cmd=False, upd=False), Seg(0.2)],
        [
            (S(1), OFFBOARD, MOTORS_OFF, R_GATE_SPEED),
            (S(2), MOTORS_OFF, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "a fresh command still flagged does not clear the cause": (
        [FLY, Seg(1.0, cmd=False, upd=False), Seg(0.5, cmd=False)],
        [(S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST)],
    ),
    "not flying (resting on the floor) -> idle": (
        [Seg(0.5, c=0.3 * hb.G, state={"z": 0.02}), Seg(0.5, cmd=None, state={"z": 0.02})],
        [(TIMEOUT, OFFBOARD, IDLE, R_NOT_FLYING)],
    ),
    "not flying -> idle on the mocap flag too": (
        [Seg(0.5, state={"z": 0.05}), Seg(0.5, cmd=False, upd=False)],
        [(S(1), OFFBOARD, IDLE, R_NOT_FLYING)],
    ),
    "little thrust commanded at height is still flying -> emergency_hover": (
        [Seg(0.5, c=0.3 * hb.G), Seg(0.5, cmd=None)],
        [(TIMEOUT, OFFBOARD, EMERGENCY_HOVER, R_CMD_TIMEOUT)],
    ),
}


AIDED = firmware_fields(Firmware(), "aided")
# the soft landing's deadline from H: twice the expected descent plus the margin
SOFT = 2.0 * H / AIDED["descent_rate"] + AIDED["landing_margin"]

# the aided profile's rows (the touchdown itself needs a plant: tests/test_aided.py)
AIDED_TABLE = {
    "aided: emergency_hover->soft_landing after 2 s, ->idle at its deadline": (
        [FLY, Seg(2.0 + SOFT + 0.5, cmd=False, upd=False)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(1, 2.0), EMERGENCY_HOVER, SOFT_LANDING, R_HOVER_ELAPSED),
            (S(1, 2.0 + SOFT), SOFT_LANDING, IDLE, R_LANDING_TIMEOUT),
        ],
    ),
    "aided: soft_landing->offboard when the cause clears": (
        [FLY, Seg(3.0, cmd=False, upd=False), Seg(0.2)],
        [
            (S(1), OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
            (S(1, 2.0), EMERGENCY_HOVER, SOFT_LANDING, R_HOVER_ELAPSED),
            (S(2), SOFT_LANDING, OFFBOARD, R_CAUSE_CLEARED),
        ],
    ),
    "aided: the entry gate is the paper's": (
        [Seg(0.05, state={"vx": 10.0}), Seg(0.2, cmd=False, upd=False)],
        [(S(1), OFFBOARD, MOTORS_OFF, R_GATE_SPEED)],
    ),
    "aided: command timeout -> hover -> soft landing": (
        [FLY, Seg(2.5, cmd=None)],
        [
            (TIMEOUT, OFFBOARD, EMERGENCY_HOVER, R_CMD_TIMEOUT),
            (None, EMERGENCY_HOVER, SOFT_LANDING, R_HOVER_ELAPSED),
        ],
    ),
}


@pytest.mark.parametrize("name", list(TABLE) + list(AIDED_TABLE))
def test_fig4_transition(name):
    segs, expected = TABLE[name] if name in TABLE else AIDED_TABLE[name]
    d = Driver(**(AIDED if name in AIDED_TABLE else {})).run(segs)
    log = firmware.transitions(d.fw[0])
    got = [(PHASES[a], PHASES[b], REASONS[r]) for _, a, b, r in log]
    want = [(PHASES[a], PHASES[b], REASONS[r]) for _, a, b, r in expected]
    assert got == want  # exactly these transitions, no others
    for j, ((t_log, *_), (when, *_)) in enumerate(zip(log, expected, strict=True)):
        if when is TIMEOUT and j > 0:  # 2 s after the timeout entry
            assert t_log - log[j - 1][0] == pytest.approx(2.0, abs=DT + 1e-9)
        elif when is TIMEOUT:
            # fires at the first step more than cmd_timeout after the last command
            last = max(t for t in d.cmd_times if t < t_log)
            assert t_log - last > 0.05 and t_log - DT - last <= 0.05 + 1e-12
        else:
            t0 = when(d)
            assert t0 - 1e-9 <= t_log <= t0 + DT + 1e-9, (t_log, t0)


def test_motors_follow_the_phase():
    """Idle and motors-off give zero thrust on every rotor; offboard and the emergency phases do
    not (Sec. IV-C: "switches off all propellers")."""
    d = Driver().run([FLY, Seg(2.0 + LAND + 0.3, cmd=False, upd=False)])
    d2 = Driver().run([Seg(0.05, state={"vx": 12.0}), Seg(0.3, cmd=False, upd=False)])
    seen = set()
    for _, phase, off in d.motors + d2.motors:
        seen.add(phase)
        assert off == (phase in (IDLE, MOTORS_OFF)), PHASES[phase]
    assert seen == {OFFBOARD, EMERGENCY_HOVER, CRASH_LANDING, IDLE, MOTORS_OFF}


def test_landing_time_uses_the_last_measured_height():
    for h in (0.3, 1.8, 4.0):
        d = Driver()
        d.run([Seg(0.3, state={"z": h}), Seg(2.01, cmd=False, upd=False)])
        assert d.fw["phase"][0] == CRASH_LANDING
        assert d.fw["landing_time"][0] == pytest.approx(math.sqrt(2 * h / 1.0), rel=1e-12)


def test_every_transition_is_logged_with_time_from_to_reason():
    d = Driver().run(
        [FLY, Seg(1.0, cmd=None), Seg(0.3), Seg(2.0 + LAND + 0.2, cmd=False, upd=False), Seg(0.1)]
    )
    log = firmware.transitions(d.fw[0])
    assert [(a, b, r) for _, a, b, r in log] == [
        (OFFBOARD, EMERGENCY_HOVER, R_CMD_TIMEOUT),
        (EMERGENCY_HOVER, OFFBOARD, R_CAUSE_CLEARED),
        (OFFBOARD, EMERGENCY_HOVER, R_MOCAP_LOST),
        (EMERGENCY_HOVER, CRASH_LANDING, R_HOVER_ELAPSED),
        (CRASH_LANDING, IDLE, R_LANDING_ELAPSED),
        (IDLE, OFFBOARD, R_CAUSE_CLEARED),
    ]
    times = [t for t, *_ in log]
    assert times == sorted(times)
    assert times[1] == pytest.approx(d.starts[2], abs=DT)
    assert times[2] == pytest.approx(d.starts[3], abs=DT)
    assert times[3] - times[2] == pytest.approx(2.0, abs=DT)
    assert times[4] - times[3] == pytest.approx(LAND, abs=DT)
    assert times[5] == pytest.approx(d.starts[4], abs=DT)
    # the record's current phase and reason are the last logged ones
    assert (d.fw["phase"][0], d.fw["reason"][0]) == (OFFBOARD, R_CAUSE_CLEARED)
    assert d.fw["n_transitions"][0] == 6


def test_transition_log_keeps_the_newest_32_in_order():
    segs = [FLY]
    for _ in range(20):  # 40 transitions: hover, back to offboard
        segs += [Seg(0.05, cmd=False, upd=False), Seg(0.05)]
    d = Driver().run(segs)
    log = firmware.transitions(d.fw[0])
    assert d.fw["n_transitions"][0] == 40
    assert len(log) == 32
    times = [t for t, *_ in log]
    assert times == sorted(times)
    assert [(a, b) for _, a, b, _ in log[:2]] == [
        (OFFBOARD, EMERGENCY_HOVER),
        (EMERGENCY_HOVER, OFFBOARD),
    ]
    assert log[-1][0] == pytest.approx(d.starts[-1], abs=DT)  # the newest is the last one
