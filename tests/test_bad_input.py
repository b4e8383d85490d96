"""Bad input never reaches the state: the firmware's own checks in receive_command and
receive_update (NaN, +-inf, out of range, stale or replayed sequence numbers), and the wire
decoder channels.messages.decode.

Method for the firmware: two vehicles get the same valid traffic; one of them also gets the bad
message. Apart from the counters of refused messages their records must stay byte-identical, at
once and after further flight, so "state unchanged" is checked field by field with no tolerance.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from channels import messages as msg
from vehicle import firmware
from vehicle import hummingbird as hb

differing_fields = None  # set by the autouse fixture below (the helper lives in conftest.py)


@pytest.fixture(autouse=True)
def _helpers(record_diff):
    global differing_fields
    differing_fields = record_diff


COUNTERS = ("rejected_cmd", "rejected_update", "stale_cmd", "stale_update")

CMD_FIELDS = ("c", "p", "q", "r")
UPD_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi")
OUT_OF_RANGE = {
    "c": (-0.1, msg.MAX_THRUST + 0.1),
    "p": (-msg.MAX_RATE - 0.1, msg.MAX_RATE + 0.1),
    "q": (-msg.MAX_RATE - 0.1, msg.MAX_RATE + 0.1),
    "r": (-msg.MAX_RATE - 0.1, msg.MAX_RATE + 0.1),
    **{k: (-msg.MAX_POSITION - 0.5, msg.MAX_POSITION + 0.5) for k in ("x", "y", "z")},
    **{k: (-msg.MAX_SPEED - 0.1, msg.MAX_SPEED + 0.1) for k in ("vx", "vy", "vz")},
    **{k: (-msg.MAX_ANGLE - 0.01, msg.MAX_ANGLE + 0.01) for k in ("phi", "theta", "psi")},
}
NONFINITE = (math.nan, math.inf, -math.inf)


class Pair:
    """A reference vehicle and a test vehicle fed the same valid traffic."""

    def __init__(self):
        self.fw, self.fp = firmware.new(2, flying=True)
        self.k = 0
        self.cmd_seq = 0
        self.upd_seq = 0

    @property
    def t(self):
        return self.k * hb.DT

    def command(self, i=None, seq=None, **vals):
        v = {"c": 10.0, "p": 0.1, "q": -0.2, "r": 0.05, **vals}
        if seq is None:
            self.cmd_seq += 1
            seq = self.cmd_seq
        rows = range(2) if i is None else [i]
        out = [
            firmware.receive_command(
                self.fw[j], self.fp[j], seq, v["c"], v["p"], v["q"], v["r"], True, self.t
            )
            for j in rows
        ]
        return out[0] if i is not None else out

    def update(self, i=None, seq=None, **vals):
        v = dict.fromkeys(UPD_FIELDS, 0.0)
        v.update({"z": 1.0, "vx": 0.3, "theta": 0.02}, **vals)
        if seq is None:
            self.upd_seq += 1
            seq = self.upd_seq
        rows = range(2) if i is None else [i]
        out = [
            firmware.receive_update(
                self.fw[j], self.fp[j], seq, *(v[n] for n in UPD_FIELDS), False, self.t
            )
            for j in rows
        ]
        return out[0] if i is not None else out

    def fly(self, steps):
        rng = np.random.default_rng(self.k)
        for _ in range(steps):
            if self.k % 13 == 0:
                assert self.command() == [True, True]
            if self.k % 80 == 0:
                assert self.update() == [True, True]
            gyro = rng.normal(0.0, 0.01, 3)
            for j in range(2):
                firmware.step(self.fw[j], self.fp[j], gyro, np.zeros(3), self.t)
            self.k += 1

    def counters(self, i):
        return {c: int(self.fw[c][i]) for c in COUNTERS}

    def same_apart_from_counters(self):
        return differing_fields(self.fw[0:1], self.fw[1:2], skip=COUNTERS) == []


def bad_command_cases():
    for f in CMD_FIELDS:
        for v in (*NONFINITE, *OUT_OF_RANGE[f]):
            yield pytest.param(f, v, id=f"{f}={v}")


def bad_update_cases():
    for f in UPD_FIELDS:
        for v in (*NONFINITE, *OUT_OF_RANGE[f]):
            yield pytest.param(f, v, id=f"{f}={v}")


@pytest.mark.parametrize("field,value", list(bad_command_cases()))
def test_bad_command_is_refused_and_counted(field, value):
    pair = Pair()
    pair.fly(100)
    before = pair.counters(1)
    seq = pair.cmd_seq + 1
    assert pair.command(i=1, seq=seq, **{field: value}) is False
    after = pair.counters(1)
    assert after["rejected_cmd"] == before["rejected_cmd"] + 1
    assert {k: v for k, v in after.items() if k != "rejected_cmd"} == {
        k: v for k, v in before.items() if k != "rejected_cmd"
    }
    assert pair.same_apart_from_counters()
    # a refused message does not use up its sequence number: the next good one with it is taken
    assert pair.command() == [True, True] and pair.cmd_seq == seq
    pair.fly(400)  # and both keep flying identically
    assert pair.same_apart_from_counters()
    assert np.isfinite(pair.fw["f_cmd"]).all() and np.isfinite(pair.fw["rate_hat"]).all()


@pytest.mark.parametrize("field,value", list(bad_update_cases()))
def test_bad_update_is_refused_and_counted(field, value):
    pair = Pair()
    pair.fly(100)
    before = pair.counters(1)
    assert pair.update(i=1, seq=pair.upd_seq + 1, **{field: value}) is False
    after = pair.counters(1)
    assert after["rejected_update"] == before["rejected_update"] + 1
    assert pair.same_apart_from_counters()
    pair.fly(400)
    assert pair.same_apart_from_counters()
    assert np.isfinite(pair.fw["v_hat"]).all() and np.isfinite(pair.fw["pos_hat"]).all()


def test_boundary_values_are_accepted():
    """The bounds themselves are valid (so the checks above refuse only what is outside)."""
    pair = Pair()
    assert pair.command(i=0, c=0.0, p=-msg.MAX_RATE, q=msg.MAX_RATE, r=msg.MAX_RATE)
    assert pair.command(i=0, c=msg.MAX_THRUST)
    assert pair.update(i=0, x=msg.MAX_POSITION, vx=-msg.MAX_SPEED, theta=msg.MAX_ANGLE)


@pytest.mark.parametrize("kind", ["command", "update"])
@pytest.mark.parametrize("offset", [0, -1, -5], ids=["replayed", "older", "much-older"])
def test_stale_sequence_numbers_are_ignored(kind, offset):
    pair = Pair()
    pair.fly(200)
    last = pair.cmd_seq if kind == "command" else pair.upd_seq
    counter = "stale_cmd" if kind == "command" else "stale_update"
    before = pair.counters(1)
    # valid values, different from what the vehicle has, so that applying them would show
    if kind == "command":
        assert pair.command(i=1, seq=last + offset, c=15.0, q=1.0) is False
    else:
        assert pair.update(i=1, seq=last + offset, x=3.0, vx=2.0, theta=0.3) is False
    after = pair.counters(1)
    assert after[counter] == before[counter] + 1
    assert sum(after.values()) == sum(before.values()) + 1
    assert pair.same_apart_from_counters()
    pair.fly(300)
    assert pair.same_apart_from_counters()


# ---------------------------------------------------------------------------------------------
# the wire: channels.messages.decode

GOOD_CMD = msg.Command(seq=7, c=9.81, p=0.1, q=-0.2, r=0.0, mocap_ok=True)
GOOD_UPD = msg.StateUpdate(
    seq=3, x=0.1, y=-0.2, z=1.0, vx=0.5, vy=0.0, vz=0.0, phi=0.01, theta=-0.02, psi=0.3
)
GOOD_POSE = msg.MocapPose(seq=1, t=0.5, x=0.0, y=0.0, z=1.0, qw=1.0, qx=0.0, qy=0.0, qz=0.0)


@pytest.mark.parametrize("good", [GOOD_CMD, GOOD_UPD, GOOD_POSE], ids=type)
def test_valid_messages_round_trip(good):
    assert msg.decode(msg.encode(good), type(good)) == good


def test_infinite_ages_are_allowed_in_telemetry():
    tel = msg.Telemetry(
        seq=0, id="hb-1", t=0.0, phase="idle", reason="none", x=0, y=0, z=0, vx=0, vy=0, vz=0,
        phi=0, theta=0, psi=0, cmd_age=math.inf, update_age=math.inf, mocap_ok=False,
        rejected_cmd=0, rejected_update=0, rejected_decode=0, stale_cmd=0, steps=0, late_steps=0,
    )  # fmt: skip
    got = msg.decode(msg.encode(tel), msg.Telemetry)
    assert got.cmd_age == math.inf and got.update_age == math.inf
    assert math.isnan(got.cmd_latency_ms)  # its "unknown" default survives too
    assert msgspec.structs.replace(got, cmd_latency_ms=0.0) == msgspec.structs.replace(
        tel, cmd_latency_ms=0.0
    )


def _garbage():
    rng = np.random.default_rng(0)
    yield b""
    yield b"\xc1"  # a byte msgpack never uses
    yield b"not msgpack at all"
    yield msgspec.msgpack.encode([1, 2, 3])
    yield msgspec.msgpack.encode("cmd")
    for n in (1, 8, 64):
        yield rng.bytes(n)


@pytest.mark.parametrize("payload", list(_garbage()), ids=lambda b: repr(b[:12]))
def test_garbage_is_rejected(payload):
    with pytest.raises(msg.RejectedMessage):
        msg.decode(payload, msg.Command)


@pytest.mark.parametrize("cut", [1, 5, 20, -1])
def test_truncated_payload_is_rejected(cut):
    raw = msg.encode(GOOD_CMD)
    with pytest.raises(msg.RejectedMessage):
        msg.decode(raw[:cut], msg.Command)


@pytest.mark.parametrize("schema", [0, msg.SCHEMA + 1, 99])
def test_wrong_schema_is_rejected(schema):
    for good in (GOOD_CMD, GOOD_UPD):
        other = msgspec.structs.replace(good, schema=schema)
        with pytest.raises(msg.RejectedMessage):
            msg.decode(msg.encode(other), type(good))


def test_wrong_tag_is_rejected():
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msg.encode(GOOD_UPD), msg.Command)
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msg.encode(GOOD_CMD), msg.StateUpdate)
    raw = msgspec.msgpack.decode(msg.encode(GOOD_CMD))
    raw["type"] = "cmdx"
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msgspec.msgpack.encode(raw), msg.Command)


@pytest.mark.parametrize("value", NONFINITE, ids=str)
@pytest.mark.parametrize(
    "good,name",
    [(GOOD_CMD, "c"), (GOOD_CMD, "q"), (GOOD_UPD, "vx"), (GOOD_UPD, "theta")]
    + [(GOOD_POSE, "t"), (GOOD_POSE, "qw")],  # these have no range for msgspec to check
)
def test_nonfinite_values_are_rejected(good, name, value):
    bad = msgspec.structs.replace(good, **{name: value})
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msg.encode(bad), type(good))


@pytest.mark.parametrize(
    "name,value",
    [("c", 100.5), ("c", -1.0), ("p", 51.0), ("seq", -1), ("c", "9.81"), ("mocap_ok", 1)],
)
def test_out_of_range_and_mistyped_fields_are_rejected(name, value):
    raw = msgspec.msgpack.decode(msg.encode(GOOD_CMD))
    raw[name] = value
    with pytest.raises(msg.RejectedMessage):
        msg.decode(msgspec.msgpack.encode(raw), msg.Command)
