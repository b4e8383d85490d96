"""The ground station for a fleet, as records: what `arena offboard` and a live campaign run.

One row per vehicle of the offboard estimator and controller (arena.offboard) and of the stage
machine (arena.stages), and the compiled calls over all rows: the very functions the lockstep
simulator runs inside its kernel. Transport-free: the caller feeds it mocap frames and what it
hears from each vehicle, and sends the state updates and commands it returns.

A vehicle whose liveliness token goes (a ``kill`` fault cut its power, its process stopped) is no
longer commanded. When its token comes back it starts from scratch: wait for its power-on
calibration, take off vertically from where it lies, fly its mission about its pad.

The vehicles of one vehicle process are heard in one telemetry batch and commanded in one
command batch per pass (channels.keys.batch, ``<source>`` the process): the station keeps each
vehicle's source, and puts the 60 Hz command slots and 10 Hz update slots of one source's vehicles
together, so that a pass commands all of them or none. A vehicle is bound to the first source
heard for it after its liveliness token appeared; rows about it from any other source are refused
and counted (``foreign_rows``), so one vehicle host cannot speak for another's vehicles.

A vehicle obeys only its owner (channels.messages.Lease): the station asks each vehicle for a
lease under its own id and a secret token, and commands only the vehicles whose telemetry names
it their owner with its lease's tag. It asks when the vehicle has no owner, its owner's
liveliness token has gone, or its owner is an earlier station of the same id, or always with
``take_over``; a vehicle another live ground station owns is left alone.
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass

import numpy as np

from arena import offboard, stages
from arena.pads import spawn_position
from channels import messages as msg
from vehicle.jit import jit
from vehicle.phases import PHASES


@dataclass
class MissionSpec:
    """What `arena offboard` flies every vehicle through (its task, arena.stages)."""

    kind: str = "hover"  # hover | circle | line (arena.stages.TASKS)
    height: float = 1.0
    speed: float = 1.0  # m/s along circles / lines
    radius: float = 0.6  # circle radius, m
    length: float = 1.0  # line length, m (2 m pad pitch: room for the turn-around overshoot)
    takeoff_speed: float = 0.6  # m/s
    land_speed: float = 0.5  # m/s
    telemetry_timeout: float = 0.5  # s of silence: data channel lost, land (Sec. III)
    retakeoff: bool = True  # take off again once an emergency-landed vehicle sees mocap
    # no frame for this long: mocap lost. The simulator's 20 ms (OFFBOARD_PARAMS) is 4 frames;
    # live, one descheduled Python process on a shared host can stall that long, so 50 ms here
    mocap_timeout: float = 0.05
    # (drag_lin 1/s, drag_quad 1/m) fed forward by the controller: the fleet's identified drag
    # (vehicle.config.Vehicle.feedforward() of the model the vehicles fly, `--model`)
    feedforward: tuple[float, float] = (0.0, 0.0)

    def params(self) -> dict:
        """The GROUND_PARAMS fields of this mission."""
        return dict(
            task=stages.TASKS.index(self.kind),
            height=self.height,
            speed=self.speed,
            radius=self.radius,
            length=self.length,
            takeoff_speed=self.takeoff_speed,
            land_speed=self.land_speed,
            data_silence=self.telemetry_timeout,
            retakeoff=self.retakeoff,
        )


@dataclass
class Track:
    """A vehicle the station knows, beside its record rows (which ``index`` points to)."""

    vid: str
    index: int
    present: bool = True
    t_gone: float = -math.inf  # when its token went
    reason: str = ""  # the reason of its last transition, as it reported it
    owner: str = ""  # its owner, as it reported it
    epoch: int = 0  # its lease's epoch, as it reported it
    t_asked: float = -math.inf  # when we last asked it for a lease
    source: str = ""  # the vehicle process whose batches speak for it ("" not yet bound)
    cmd_link: object = None  # its command and data links' models (channels.link.new_link)
    upd_link: object = None
    lease_pub: object = None
    t_told: float = math.nan  # the t_stage of the stay on the floor last reported (Ground.stuck)


@jit
def ingest(ob, op, frames, n, t_now, upd, due) -> None:
    """frames rows (index, t_capture, x, y, z, qw, qx, qy, qz): frame_received for each."""
    for j in range(n):
        i = int(frames[j, 0])
        due[j] = offboard.frame_received(ob[i], op[i], frames[j, 2:9], frames[j, 1], t_now, upd[j])


@jit
def supervise_all(gs, gp, ob, op, mission, present, t) -> None:
    """The stage machine for every present vehicle."""
    for i in range(gs.shape[0]):
        if present[i]:
            stages.supervise(gs[i], gp[i], ob[i], op[i], mission[i], t)


@jit
def commands(gs, ob, op, mission, present, t, cmd, due) -> None:
    """The commands due now (arena.stages.command) of every present vehicle."""
    for i in range(gs.shape[0]):
        due[i] = present[i] and stages.command(gs[i], ob[i], op[i], mission[i], t, cmd[i])


LEASE_RETRY = 0.2  # s between two lease requests to one vehicle
TOKEN_GRACE = 1.0  # s: telemetry still coming this long after a token went brings it back


class Ground:
    """Records and stage machine of the ground station for a fleet; transport-free.

    ``owner`` is the station's id (its liveliness token is alive/offboard/<owner>), ``token`` the
    secret of its leases; ``take_over`` asks for every vehicle, owned or not."""

    def __init__(
        self,
        spec: MissionSpec | None = None,
        capacity: int = 16,
        owner: str = "ground",
        take_over: bool = False,
    ):
        self.spec = spec or MissionSpec()
        self.owner = owner
        self.token = secrets.randbelow(2**62 - 1) + 1
        self.tag = msg.lease_tag(self.token)
        self.take_over = take_over
        self.grounds_alive: set[str] = set()  # ground stations whose token is alive
        self.tracks: dict[str, Track] = {}
        self.by_index: list[Track] = []
        self.sources: dict[str, int] = {}  # vehicle process -> its slot number (command phase)
        self.foreign_rows = 0  # batch rows refused: about a vehicle bound to another source
        self._alloc(capacity)

    def _alloc(self, cap: int) -> None:
        ob, op, mi = offboard.new(cap)
        gs, gp = stages.GROUND_STATE.new(cap), stages.GROUND_PARAMS.new(cap, **self.spec.params())
        present = np.zeros(cap, dtype=np.bool_)
        owned = np.zeros(cap, dtype=np.bool_)
        op["mocap_timeout"] = self.spec.mocap_timeout
        op["drag_lin"], op["drag_quad"] = self.spec.feedforward
        old = getattr(self, "ob", None)
        if old is not None:
            n = len(old)
            ob[:n], op[:n], mi[:n] = self.ob, self.op, self.mission
            gs[:n], gp[:n], present[:n] = self.gs, self.gp, self.present
            owned[:n] = self.owned
        self.ob, self.op, self.mission, self.gs, self.gp = ob, op, mi, gs, gp
        self.present = present  # its liveliness token is alive
        self.owned = owned  # it obeys us
        self.active = np.zeros(cap, dtype=np.bool_)  # present and owned: run, command
        self.cmd = np.zeros((cap, 5))
        self.due = np.zeros(cap, dtype=np.bool_)

    # ------------------------------------------------------------------------ the fleet
    def add(self, vid: str, t: float) -> Track:
        """A vehicle appeared (its liveliness token, or its telemetry): start it from scratch."""
        tr = self.tracks.get(vid)
        if tr is not None:
            if not tr.present:
                # came back (its power back on after a kill, its process restarted, the router
                # back): forget what its old telemetry said, so that only fresh telemetry (idle
                # after the power-on calibration) can take it off again
                self._reset(tr, t)
                tr.present = True
                tr.reason = ""
                tr.source = ""  # a restarted process may host it under another source
                self.present[tr.index] = True
            return tr
        i = len(self.by_index)
        if i >= len(self.ob):
            self._alloc(2 * len(self.ob))
        tr = Track(vid, i)
        self.tracks[vid] = tr
        self.by_index.append(tr)
        self.present[i] = True
        # its pad (where the vehicle process powered it on): the hover point even when we meet
        # it already flying (a restarted ground station), so it can be taken over in the air
        gs = self.gs[i]
        gs["home"] = spawn_position(vid)
        gs["has_home"] = True
        self.gp["cmd_phase"][i] = stages.cmd_phase(i, float(self.op["period"][i]))
        self._reset(tr, t)
        return tr

    def _reset(self, tr: Track, t: float) -> None:
        i = tr.index
        # a fresh estimate and mission; the sequence numbers go on: the vehicle counts them per
        # lease (vehicle.host.grant), and its lease outlives our view of its token
        seqs = int(self.ob["cmd_seq"][i]), int(self.ob["upd_seq"][i])
        self.ob[i] = offboard.OFFBOARD_STATE.new(1)[0]
        self.ob["cmd_seq"][i], self.ob["upd_seq"][i] = seqs
        self._update_slot(i, t)
        self.mission[i] = offboard.MISSION.new(1)[0]
        gs = self.gs[i]
        gs["stage"], gs["t_stage"] = stages.WAIT, t
        gs["t_heard"], gs["phase"], gs["calibrating"] = -math.inf, stages.NO_PHASE, False

    def remove(self, vid: str, t: float) -> None:
        """A vehicle's token went: stop commanding it."""
        tr = self.tracks.get(vid)
        if tr is not None:
            tr.present = False
            tr.t_gone = t
            self.present[tr.index] = False
            self.gs["stage"][tr.index], self.gs["t_stage"][tr.index] = stages.WAIT, t

    def heard(
        self,
        vid: str,
        phase: str,
        reason: str,
        t: float,
        owner: str = "",
        epoch: int = 0,
        tag: int | None = None,
        source: str = "",
    ) -> Track | None:
        """The vehicle's telemetry arrived at t: what it says of itself (discovered if new).

        A vehicle whose token went but whose telemetry still comes TOKEN_GRACE s later is there
        (its token's return was not heard: a router restart can lose it) and is met afresh, as
        if its token had come back; telemetry that was merely in flight at its loss is not.
        ``source``: the vehicle process whose batch carried it (see :meth:`bind`); None is
        returned, and nothing applied, for a row from a source the vehicle is not bound to."""
        tr = self.tracks.get(vid)
        if source and tr is not None and tr.source and tr.source != source:
            self.foreign_rows += 1
            return None
        if tr is None or (not tr.present and t - tr.t_gone > TOKEN_GRACE):
            tr = self.add(vid, t)
        if source and not tr.source:
            self.bind(tr, source, t)
        if tr.present:
            gs = self.gs[tr.index]
            gs["t_heard"] = t
            gs["phase"] = PHASES.index(phase) if phase in PHASES else stages.NO_PHASE
            gs["calibrating"] = reason == "calibrating"
            tr.reason = reason
            self._owner(tr, owner, epoch, self.tag if tag is None else tag, t)
        return tr

    def bind(self, tr: Track, source: str, t: float) -> None:
        """Bind the vehicle to the vehicle process ``source`` and give it that source's command
        and update slots: one command batch and one update batch per source and slot."""
        tr.source = source
        slot = self.sources.setdefault(source, len(self.sources))
        i = tr.index
        period = float(self.op["period"][i])
        self.gp["cmd_phase"][i] = stages.cmd_phase(slot, period)
        if stages.commanding(int(self.gs["stage"][i])):  # already flying: move it to the slot
            self.ob["t_next_ctrl"][i] = t + (self.gp["cmd_phase"][i] - t) % period
        self._update_slot(i, t)

    def _update_slot(self, i: int, t: float) -> None:
        """Its next state update on its source's slot of the update period."""
        tr = self.by_index[i]
        if not tr.source:
            return
        up = float(self.op["update_period"][i])
        phase = stages.cmd_phase(self.sources[tr.source], up)
        self.ob["t_next_update"][i] = t + (phase - t) % up

    def _owner(self, tr: Track, owner: str, epoch: int, tag: int, t: float) -> None:
        tr.owner, tr.epoch = owner, epoch
        mine = owner == self.owner and tag == self.tag
        if self.owned[tr.index] and not mine:  # taken over: it starts from scratch if it returns
            self.gs["stage"][tr.index], self.gs["t_stage"][tr.index] = stages.WAIT, t
        self.owned[tr.index] = mine

    def lease_requests(self, t: float) -> list[tuple[Track, msg.Lease]]:
        """The lease requests due now: a vehicle that is not ours, whose owner is gone (or none),
        or any with ``take_over``; at most one per LEASE_RETRY s each."""
        out = []
        for tr in self.by_index:
            if not tr.present or self.owned[tr.index] or t - tr.t_asked < LEASE_RETRY:
                continue
            others = tr.owner and tr.owner != self.owner and tr.owner in self.grounds_alive
            if self.take_over or not others:
                tr.t_asked = t
                out.append(
                    (tr, msg.Lease(owner=self.owner, token=self.token, take_over=self.take_over))
                )
        return out

    def others(self) -> dict[str, str]:
        """Vehicles another live ground station owns: vid -> owner."""
        return {
            tr.vid: tr.owner
            for tr in self.by_index
            if tr.present and tr.owner and tr.owner != self.owner
            and tr.owner in self.grounds_alive
        }  # fmt: skip

    def stage(self, vid: str) -> str:
        return stages.STAGES[int(self.gs["stage"][self.tracks[vid].index])]

    def waiting_for(self, tr: Track, t: float) -> str:
        """Why a vehicle on the floor (WAIT or GROUNDED) is not taken off now: the conditions of
        arena.stages.supervise it does not meet, in words for the operator ("" if none)."""
        i = tr.index
        gs, o = self.gs[i], self.ob[i]
        ph = int(gs["phase"])
        why = []
        if not self.owned[i]:
            why.append(f"it obeys {tr.owner or 'no one'}, not us")
        if t - gs["t_heard"] >= self.gp["data_silence"][i]:
            why.append("not heard")
        if not self.mocap_ok(i, t):
            age = t - o["t_frame_rx"]
            last = f"the last {age:.1f} s ago" if math.isfinite(age) else "none yet"
            why.append(f"not seen by mocap ({int(o['n_frames'])} frames, {last})")
        if ph not in (stages.IDLE, stages.MOTORS_OFF):
            why.append(f"phase {PHASES[ph] if ph >= 0 else 'unknown'}")
        elif o["pos"][2] >= 0.15 and (gs["stage"] == stages.GROUNDED or ph != stages.IDLE):
            why.append(f"not on the floor (z {o['pos'][2]:.2f} m)")
        if gs["calibrating"]:
            why.append("calibrating")
        if not stages.inside(self.gp[i], o):
            x, y, z = o["pos"]
            why.append(f"outside the arena volume (at {x:+.2f}, {y:+.2f}, {z:+.2f})")
        return ", ".join(why)

    def stuck(self, t: float, after: float) -> list[tuple[Track, str]]:
        """The present vehicles on the floor (WAIT, GROUNDED) for more than ``after`` s and what
        each waits for (:meth:`waiting_for`); each stay is reported once."""
        out = []
        for tr in self.by_index:
            gs = self.gs[tr.index]
            if not tr.present or gs["stage"] not in (stages.WAIT, stages.GROUNDED):
                continue
            if t - gs["t_stage"] > after and gs["t_stage"] != tr.t_told:
                tr.t_told = float(gs["t_stage"])
                out.append((tr, self.waiting_for(tr, t) or "its next pass"))
        return out

    def mocap_ok(self, i: int, t: float) -> bool:
        o = self.ob[i]
        return bool(
            o["n_frames"] > self.op["recovery_frames"][i]
            and t - o["t_frame_rx"] <= self.op["mocap_timeout"][i]
        )

    # ------------------------------------------------------------------------ one pass
    def ingest(self, frames: np.ndarray, n: int, t: float, upd: np.ndarray, due: np.ndarray):
        """n mocap frames (rows: index, t_capture, pose) at t; due[j]: upd[j] is to be sent."""
        ingest(self.ob, self.op, frames, n, t, upd, due)

    def take_off(self, tr: Track, t: float) -> None:
        """Take the vehicle off now, whatever it last reported."""
        i = tr.index
        stages.take_off(self.gs[i], self.gp[i], self.ob[i], self.op[i], self.mission[i], t)

    def update_stages(self, t: float) -> None:
        np.logical_and(self.present, self.owned, out=self.active)
        supervise_all(self.gs, self.gp, self.ob, self.op, self.mission, self.active, t)

    def step_commands(self, t: float) -> list[tuple[Track, np.ndarray]]:
        """Commands due now: (track, (c, p, q, r, mocap_ok))."""
        np.logical_and(self.present, self.owned, out=self.active)
        commands(self.gs, self.ob, self.op, self.mission, self.active, t, self.cmd, self.due)
        return [(self.by_index[i], self.cmd[i]) for i in np.flatnonzero(self.due)]


def warm_up(g: Ground | None = None, frames=None, upd=None, due=None) -> None:
    """Compile (or load) every kernel the loop calls, before the first vehicle depends on it."""
    g = g or Ground()
    frames = np.zeros((1, 9)) if frames is None else frames
    upd = np.zeros((1, 10)) if upd is None else upd
    due = np.zeros(1, dtype=np.bool_) if due is None else due
    g.ingest(frames, 0, 0.0, upd, due)
    g.update_stages(0.0)
    g.step_commands(0.0)
