"""The lockstep simulator is deterministic (docs/architecture.md, principles 1-3): the same seeds
give the same bytes, other seeds give other bytes, and a vehicle's run does not depend on which
other vehicles share its batch, on the number of threads, or on running in chunks.

Every comparison here is exact (bytes): the recording array as a whole, the records field by
field (their dtypes are aligned, and numpy does not promise to copy the padding).
"""

from __future__ import annotations

import dataclasses

import numba
import numpy as np
import pytest

from arena import missions, sim, stages
from vehicle import hummingbird as hb
from vehicle.phases import MOTORS_OFF, OFFBOARD

T_END = 6.0
REC_EVERY = 8
SEEDS = [11, 22, 33, 44, 55, 66]
RECORDS = tuple(f.name for f in dataclasses.fields(sim.Batch))

# one row per vehicle: every source of randomness on, and every kind of fault
REAL = {
    "rotor_drag": hb.ROTOR_DRAG,
    "frame_drag_xy": hb.FRAME_DRAG_XY,
    "frame_drag_z": hb.FRAME_DRAG_Z,
    "inflow_gain": hb.INFLOW_GAIN,
    "motor_tau": hb.MOTOR_TAU,
    "gyro_noise": hb.GYRO_NOISE_DENSITY,
    "gyro_bias": (0.004, -0.006, 0.002),
    "gamma": (1.02, 0.97, 1.01, 0.99),
}
SPECS = [
    {
        "pp": {"gyro_noise": hb.GYRO_NOISE_DENSITY},
        "fp": {"auto_calibrate": True},
        "sim": {"fault_kind": sim.MOCAP_OUTAGE, "trigger_value": 1.5, "duration": 1.0},
    },
    {
        "pp": REAL,
        "mission": {"kind": missions.LINE, "p0": (-3.0, 0.0, 1.5), "v": (4.0, 0.0, 0.0)},
        "sim": {"fault_kind": sim.MOCAP_OUTAGE, "trigger": sim.X_CROSSES, "not_before": 0.5},
    },
    {
        "pp": REAL,
        "mission": {"kind": missions.LINE, "p0": (-2.0, -1.0, 1.2), "v": (2.0, 0.5, 0.0)},
        "link_cmd": {"jitter": 0.004, "loss": 0.05},
        "link_data": {"jitter": 0.01, "loss": 0.1},
        "sim": {"fault_kind": sim.COMMAND_LOSS, "trigger_value": 1.0},
    },
    {
        "pp": REAL,
        "mission": {"kind": missions.CIRCLE, "p0": (0.0, 0.0, 1.5), "a": (1.0, 1.5)},
        "link_mocap": {"jitter": 0.003, "loss": 0.02},
        "sim": {"fault_kind": sim.OCCLUSION, "trigger_value": 1.2, "duration": 0.4},
    },
    {
        "pp": {"gyro_noise": hb.GYRO_NOISE_DENSITY},
        "sim": {"fault_kind": sim.MOCAP_OUTAGE, "trigger_value": 0.85, "corrupt_theta": 1.2},
    },
    {  # the emergency hover overshoots into the net at x = 5 m: caught, it falls
        "pp": REAL,
        "mission": {"kind": missions.LINE, "p0": (1.0, 2.0, 1.2), "v": (4.0, 0.0, 0.0)},
        "sim": {"fault_kind": sim.MOCAP_OUTAGE, "trigger": sim.X_CROSSES, "trigger_value": 3.0},
    },
]


def build(specs, seeds):
    b = sim.new_batch(len(specs), seeds=seeds)
    for i, spec in enumerate(specs):
        for rec, fields in spec.items():
            arr = getattr(b, rec)
            for name, value in fields.items():
                arr[name][i] = value
    sim.prepare(b)
    return b


def run(specs, seeds, t_end=T_END):
    b = build(specs, seeds)
    rec = sim.run(b, t_end, rec_every=REC_EVERY)
    return b, rec


def assert_same_vehicle(b1, i1, b2, i2, record_diff):
    for name in RECORDS:
        a = getattr(b1, name)[i1 : i1 + 1]
        c = getattr(b2, name)[i2 : i2 + 1]
        assert record_diff(a, c) == [], name


@pytest.fixture(scope="module")
def reference():
    return run(SPECS, SEEDS)


def test_the_scenarios_do_what_they_say(reference):
    """Guard against a vacuous comparison: the faults fired and the vehicles did different
    things (emergencies, a motors-off from the corrupted estimate, a recovery)."""
    b, rec = reference
    assert np.isfinite(b.sim["t_onset"]).all()
    assert b.fw["n_transitions"].min() >= 1
    assert b.fw["phase"][4] == MOTORS_OFF  # 1.2 rad corrupt pitch fails the gate
    assert b.fw["phase"][0] == OFFBOARD  # mocap came back
    assert b.ps["caught"][5] and not b.ps["caught"][:5].any()  # the net caught one
    assert b.link_cmd["dropped"][2] > 0 and b.link_mocap["dropped"][3] > 0
    n = len(SPECS)
    assert rec.shape == (n, int(round(T_END / hb.DT)) // REC_EVERY + 1, sim.NREC)
    assert len({rec[i, :, 1:7].tobytes() for i in range(n)}) == n


def test_same_seeds_same_bytes(reference, record_diff):
    b1, rec1 = reference
    b2, rec2 = run(SPECS, SEEDS)
    assert rec1.tobytes() == rec2.tobytes()
    for i in range(len(SPECS)):
        assert_same_vehicle(b1, i, b2, i, record_diff)


def test_different_seeds_differ(reference):
    b1, rec1 = reference
    b2, rec2 = run(SPECS, [s + 1000 for s in SEEDS])
    for i in range(len(SPECS)):
        # every vehicle has gyro noise, so each one's trajectory must change
        assert rec1[i].tobytes() != rec2[i].tobytes(), i
        assert b1.ps["pos"][i].tobytes() != b2.ps["pos"][i].tobytes(), i
        assert b1.ps["rng"][i] != b2.ps["rng"][i]


@pytest.mark.parametrize("i", range(len(SPECS)))
def test_alone_or_in_the_batch(reference, record_diff, i):
    b5, rec5 = reference
    b1, rec1 = run([SPECS[i]], [SEEDS[i]])
    assert rec1[0].tobytes() == rec5[i].tobytes()
    assert_same_vehicle(b1, 0, b5, i, record_diff)


def test_batch_order_does_not_matter(reference, record_diff):
    b5, rec5 = reference
    order = [3, 5, 0, 4, 2, 1]
    b, rec = run([SPECS[j] for j in order], [SEEDS[j] for j in order])
    for k, j in enumerate(order):
        assert rec[k].tobytes() == rec5[j].tobytes()
        assert_same_vehicle(b, k, b5, j, record_diff)


def test_thread_count_does_not_matter(reference, record_diff):
    b5, rec5 = reference
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        b, rec = run(SPECS, SEEDS)
    finally:
        numba.set_num_threads(n)
    assert rec.tobytes() == rec5.tobytes()
    for i in range(len(SPECS)):
        assert_same_vehicle(b, i, b5, i, record_diff)


def test_running_in_chunks_is_the_same_run(record_diff):
    """test_calibration continues fault-free runs in chunks; that must not change them."""
    specs = [SPECS[0] | {"sim": {}}, {"pp": REAL, "fp": {"auto_calibrate": True}}]
    seeds = [1, 2]
    whole = build(specs, seeds)
    sim.run(whole, 4.0)
    parts = build(specs, seeds)
    for t in np.arange(0.25, 4.0 + 1e-9, 0.25):
        parts.gs["stage"] = stages.MISSION  # reopen the trial each chunk ended
        sim.run(parts, float(t))
    assert whole.fw["n_calibrations"].min() >= 1  # a calibration window completed in there
    for i in range(2):
        assert_same_vehicle(whole, i, parts, i, record_diff)


def test_kernel_cache_follows_every_model_source(tmp_path):
    """Numba re-validates a cached kernel against its own file only; the cache directory is keyed
    by all model sources instead, so an edited callee (arena/offboard.py, called from arena/sim.py
    and arena/ground.py kernels) or frozen constant gets fresh kernels, and code outside the
    kernels (arena/launcher.py) does not force a recompile."""
    import shutil

    from vehicle import jit

    root = jit._ROOT
    for pkg in ("vehicle", "arena", "mocap", "channels"):
        (tmp_path / pkg).mkdir()
        for p in (root / pkg).glob("*.py"):
            shutil.copy(p, tmp_path / pkg / p.name)
    base = jit.source_digest(tmp_path)
    assert base == jit.source_digest(root)
    (tmp_path / "arena" / "launcher.py").write_text("# not a kernel\n")
    assert jit.source_digest(tmp_path) == base
    for edited in ("arena/offboard.py", "vehicle/hummingbird.py", "channels/faults.py"):
        f = tmp_path / edited
        text = f.read_text()
        f.write_text(text + "\n# edited\n")
        assert jit.source_digest(tmp_path) != base, edited
        f.write_text(text)
    assert jit.cache_dir().endswith(jit.source_digest())
    import os

    assert os.environ["NUMBA_CACHE_DIR"]  # set for this process and every child it starts
