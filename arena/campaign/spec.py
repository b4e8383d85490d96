"""The campaign file: a TOML document decoded with validation into msgspec Structs.

Every table forbids unknown keys and every number carries a range (NaN and infinity fail the
range checks), so a typo or an impossible value is refused with the key's path, e.g.
``campaigns/x.toml: Invalid enum value 'meteor' - at `$.case[0].fault.kind```.

Units are SI unless the key says otherwise (``_deg``). Every [vehicle] error term defaults to zero:
a file without [vehicle] flies the paper's ideal vehicle. [firmware] defaults are the paper's.

    name = "example"
    seed = 1
    trials = 10                      # per case, unless the case says otherwise
    duration = 8.0                   # s of simulated time per trial
    lead_time = 0.5                  # s of offboard flight before the fault
    height = 1.5                     # m
    nets = true                      # the arena's nets catch a vehicle (false: open space)
    [vehicle]  ...                   # error model (Vehicle)
    [firmware] ...                   # onboard parameters (Firmware)
    [link]     ...                   # channel delays (Link)
    profiles = ["paper", "aided"]    # fly every trial with each firmware profile
    [[case]]
    name = "4 m/s"
    initial_speed = 4.0              # m/s along +x
    initial_climb = 0.0              # m/s upwards
    height = 1.5                     # m at the fault (default: the campaign's)
    fault = { kind = "mocap_outage", trigger = "x_crosses", at = 0.0 }
    vehicle = { rotor_drag = 0.3 }   # this case's changes to [vehicle] / [firmware]
    firmware = { aided = { learning = false } }
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec

from channels.args import UsageError
from channels.faults import SIM_KINDS
from vehicle.config import IDEAL_VEHICLE, Firmware, Profile, Range, Vehicle

__all__ = ["IDEAL_VEHICLE", "Campaign", "Case", "Fault", "Firmware", "Link", "Vehicle", "decode"]


Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Delay = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Trials = Annotated[int, msgspec.Meta(ge=1, le=100_000)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f\x7f]+$")]

ARENA_HALF = 5.0  # m, half-width of the arena (vehicle.plant PLANT_PARAMS.arena_half)
ARENA_HEIGHT = 10.0  # m
FaultKind = Literal[SIM_KINDS]  # channels.faults: the one fault vocabulary


class Link(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The three channels (channels.link LINK) and the data-channel update rate.

    The defaults make N = 21 steps: 10 ms mocap latency + 16.25 ms data channel = 26.25 ms."""

    cmd_delay: Delay = 0.005  # s, command channel, ground -> vehicle
    data_delay: Delay = 0.01625  # s, data channel (state updates), ground -> vehicle
    mocap_delay: Delay = 0.010  # s, frame grab -> ground station
    cmd_jitter: Delay = 0.0  # s, extra delay uniform in [0, jitter]
    data_jitter: Delay = 0.0
    mocap_jitter: Delay = 0.0
    cmd_loss: Probability = 0.0  # probability that a message is dropped
    data_loss: Probability = 0.0
    mocap_loss: Probability = 0.0
    update_rate_hz: Range(0.0, 200.0, lo_open=True) = 10.0  # state updates, Sec. V-A


class Fault(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """What fails, when, and for how long.

    trigger "x_crosses": the fault starts when the vehicle's x reaches ``at`` (m), but not before
    lead_time; the vehicle starts lead_time before that line, so it faults at about lead_time
    (exactly lead_time when it starts on the line: hover). trigger "time": at ``at`` s of
    simulated time from the start of the run. ``duration`` absent: the fault never clears.
    """

    kind: FaultKind
    trigger: Literal["x_crosses", "time"] = "x_crosses"
    at: Range(-1e3, 1e3) = 0.0
    duration: Range(0.0, 3600.0, lo_open=True) | None = None  # s; absent: never clears
    corrupt_theta_deg: Range(-180.0, 180.0) = 0.0  # added to the onboard pitch estimate at onset
    corrupt_speed: Range(-50.0, 50.0) = 0.0  # m/s added to the onboard v_x estimate at onset


class Case(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: Name
    initial_speed: Range(0.0, 50.0)  # m/s along +x
    initial_climb: Range(-5.0, 5.0) = 0.0  # m/s upwards (a take-off, a descent)
    height: Range(0.0, ARENA_HEIGHT, lo_open=True) | None = None  # m at the fault; default: the
    # campaign's. The vehicle starts lead_time of climb below it.
    trials: Trials | None = None  # default: the campaign's
    fault: Fault | None = None  # absent: a fault-free baseline
    vehicle: dict | None = None  # keys of [vehicle] that this case changes
    firmware: dict | None = None  # keys of [firmware] (and its [firmware.aided]) it changes


class Campaign(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: Name
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
    case: Annotated[list[Case], msgspec.Meta(min_length=1, max_length=1000)]
    description: str = ""
    trials: Trials = 10
    duration: Range(0.0, 600.0, lo_open=True) = 8.0  # s
    lead_time: Range(0.0, 60.0) = 0.5  # s
    height: Range(0.0, ARENA_HEIGHT, lo_open=True) = 1.5  # m
    ideal_too: bool = False  # also fly every trial on the ideal vehicle
    profiles: Annotated[list[Profile], msgspec.Meta(min_length=1, max_length=2)] | None = None
    # the firmware profiles every trial is flown with (default: [firmware] profile alone)
    # the arena's nets and ceiling catch a vehicle that reaches them (vehicle.plant); false: open
    # space, where crossing them is only recorded (the simulator only: live, the nets are there)
    nets: bool = True
    vehicle: Vehicle = msgspec.field(default_factory=Vehicle)
    firmware: Firmware = msgspec.field(default_factory=Firmware)
    link: Link = msgspec.field(default_factory=Link)

    def trials_of(self, case: Case) -> int:
        return case.trials if case.trials is not None else self.trials

    def profiles_of(self) -> list[str]:
        """The firmware profiles of the run, in order."""
        return list(self.profiles) if self.profiles else [self.firmware.profile]

    def vehicle_of(self, case: Case) -> Vehicle:
        """[vehicle] with the case's changes."""
        return _merged(self.vehicle, case.vehicle, Vehicle)

    def firmware_of(self, case: Case) -> Firmware:
        """[firmware] with the case's changes."""
        return _merged(self.firmware, case.firmware, Firmware)

    def height_of(self, case: Case) -> float:
        """The height at the fault."""
        return self.height if case.height is None else case.height

    def start_z(self, case: Case) -> float:
        """Where the mission starts: lead_time of climb below the height at the fault."""
        return self.height_of(case) - case.initial_climb * self.lead_time

    def start_x(self, case: Case) -> float:
        """Where the line mission starts: lead_time of flight before the trigger line."""
        f = case.fault
        line = f.at if f is not None and f.trigger == "x_crosses" else 0.0
        return line - case.initial_speed * self.lead_time


def _deep(base: dict, changes: dict) -> dict:
    out = dict(base)
    for k, v in changes.items():
        out[k] = _deep(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _merged(base, changes: dict | None, typ):
    if not changes:
        return base
    return msgspec.convert(_deep(msgspec.to_builtins(base), changes), typ)


def _at(path: str) -> str:
    return f" - at `{path}`"


def check(c: Campaign) -> None:
    """Rules that span several keys; raises ValueError with msgspec's ``- at `$.path``` style."""
    names: dict[str, int] = {}
    for i, case in enumerate(c.case):
        if case.name in names:
            raise ValueError(
                f"duplicate case name {case.name!r} (also $.case[{names[case.name]}])"
                + _at(f"$.case[{i}].name")
            )
        names[case.name] = i
        for key, typ in (("vehicle", Vehicle), ("firmware", Firmware)):
            try:
                _merged(getattr(c, key), getattr(case, key), typ)
            except msgspec.ValidationError as exc:
                text = str(exc).replace("`$", f"`$.case[{i}].{key}")
                raise ValueError(
                    text if " - at `$" in text else text + _at(f"$.case[{i}].{key}")
                ) from None
        z0 = c.start_z(case)
        if not 0.05 <= z0 <= ARENA_HEIGHT:
            raise ValueError(
                f"the vehicle would start at z = {z0:.3g} m (height {c.height_of(case):g} m "
                f"less {c.lead_time:g} s of climb at {case.initial_climb:g} m/s): it must start "
                "in the air" + _at(f"$.case[{i}]")
            )
        x0 = c.start_x(case)
        if abs(x0) > ARENA_HALF:
            raise ValueError(
                f"the vehicle would start at x = {x0:.3g} m, outside the arena (|x| <= "
                f"{ARENA_HALF:g} m): lower initial_speed or lead_time" + _at(f"$.case[{i}]")
            )
        f = case.fault
        if f is None:
            continue
        if f.trigger == "time" and not (0.0 <= f.at < c.duration):
            raise ValueError(
                f"a time trigger must lie in [0, duration = {c.duration:g} s), got {f.at:g}"
                + _at(f"$.case[{i}].fault.at")
            )
        if f.trigger == "x_crosses":
            if abs(f.at) > ARENA_HALF:
                raise ValueError(
                    f"the trigger line x = {f.at:g} m is outside the arena (|x| <= "
                    f"{ARENA_HALF:g} m)" + _at(f"$.case[{i}].fault.at")
                )
            if c.lead_time >= c.duration:
                raise ValueError(
                    f"lead_time ({c.lead_time:g} s) must be shorter than duration "
                    f"({c.duration:g} s), or no fault would start" + _at("$.lead_time")
                )


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def decode(text: str | bytes, source: str = "<campaign>") -> Campaign:
    """Decode and check a campaign document; any problem -> UsageError naming source and key."""
    try:
        c = msgspec.toml.decode(text, type=Campaign)
        check(c)
    except msgspec.ValidationError as exc:
        msg = str(exc)
        if " - at `$" not in msg:
            msg += _at("$")  # msgspec omits the path for the top-level table
        raise UsageError(f"{source}: {_one_line(msg)}") from None
    except msgspec.DecodeError as exc:  # malformed TOML (or not UTF-8)
        raise UsageError(f"{source}: malformed TOML: {_one_line(exc)}") from None
    except ValueError as exc:
        raise UsageError(f"{source}: {_one_line(exc)}") from None
    return c


def load(path: str | Path) -> Campaign:
    """Read and decode a campaign file; a missing or unreadable file is a one-line UsageError."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"{path}: no such campaign file") from None
    except IsADirectoryError:
        raise UsageError(f"{path}: is a directory, not a campaign file") from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return decode(data, str(path))
