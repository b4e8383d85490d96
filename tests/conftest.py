"""Shared set-up for the tests.

Numba cache: vehicle.jit keeps the compiled kernels in a directory keyed by a digest of the model
sources, so a test never runs a stale kernel after an edit to a function it calls (see its
docstring).

Credentials: every test run has a state directory of its own (ARENA_STATE_DIR, inherited by the
processes tests start), so no test reads or writes the user's.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pytest

import vehicle.jit  # noqa: F401  (the kernel cache directory)
from vehicle import firmware, onboard, plant
from vehicle import hummingbird as hb
from vehicle.rotation import euler_to_quat, quat_to_euler


def emergency_flight(
    m: int,
    t_end: float,
    v0=(0.0, 0.0, 0.0),
    psi: float = 0.0,
    z0: float = 3.0,
    hover_time: float = 3.0,
    fw_params: dict | None = None,
    pp_params: dict | None = None,
    theta_hat_error: float = 0.0,
):
    """M vehicles (firmware + plant, no ground station, no updates) that are level, moving at v0
    (inertial) with yaw psi, whose firmware estimate equals the truth, and whose first step enters
    the emergency controller (the command at t = 0 carries the "mocap lost" flag). Steps
    ``t_end`` seconds and returns the time histories, one row per step (row 0 = initial state):

    t (n,), vel/pos (n, m, 3) inertial truth, euler (n, m, 3) true (psi, theta, phi),
    v_hat (n, m, 3) yawed-frame estimate, pos_hat (n, m, 3), euler_hat (n, m, 3), phase (n, m).
    """
    fw, fp = firmware.new(
        m, flying=True, hover_time=hover_time, auto_calibrate=False, **(fw_params or {})
    )
    pp = plant.PLANT_PARAMS.new(m, **(pp_params or {}))
    ps = plant.hover_state(m, z0)
    ps["quat"][:] = euler_to_quat(psi, 0.0, 0.0)
    ps["vel"][:] = v0
    ps["f"][:] = (pp["m_B"] * pp["g"] / 4.0)[:, None]
    # the gyro output at t = 0 (the plant only samples it at the end of its first step)
    ps["gyro"][:] = ps["omega"] + pp["gyro_bias"]
    c, s = math.cos(psi), math.sin(psi)
    v = np.asarray(v0, dtype=float)
    fw["v_hat"][:] = (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])  # (12)
    fw["psi_hat"] = psi
    fw["theta_hat"] = theta_hat_error
    fw["pos_hat"][:] = ps["pos"]
    fw["t_cmd"] = 0.0
    fw["cmd_c"] = hb.G
    fw["cmd_mocap_ok"] = False
    fw["t_update"] = 0.0
    fw["z_meas"] = z0
    dt = float(fp["dt"][0])
    n = int(round(t_end / dt))
    out = {
        "t": np.arange(n + 1) * dt,
        "vel": np.zeros((n + 1, m, 3)),
        "pos": np.zeros((n + 1, m, 3)),
        "euler": np.zeros((n + 1, m, 3)),
        "v_hat": np.zeros((n + 1, m, 3)),
        "pos_hat": np.zeros((n + 1, m, 3)),
        "euler_hat": np.zeros((n + 1, m, 3)),
        "phase": np.zeros((n + 1, m), dtype=int),
    }

    def record(k):
        out["vel"][k] = ps["vel"]
        out["pos"][k] = ps["pos"]
        for i in range(m):
            out["euler"][k, i] = quat_to_euler(*ps["quat"][i])
        out["v_hat"][k] = fw["v_hat"]
        out["pos_hat"][k] = fw["pos_hat"]
        out["euler_hat"][k] = np.stack([fw["psi_hat"], fw["theta_hat"], fw["phi_hat"]], -1)
        out["phase"][k] = fw["phase"]

    record(0)
    for k in range(n):
        onboard.cycle_all(fw, fp, ps, pp, k * dt)
        record(k + 1)
    return out, fw, fp, ps, pp


@pytest.fixture(scope="session", autouse=True)
def private_state_dir():
    """The run's own state directory for credentials (channels.credentials)."""
    from channels.credentials import STATE_ENV

    before = os.environ.get(STATE_ENV)
    with tempfile.TemporaryDirectory(prefix="arena-test-state-") as d:
        os.environ[STATE_ENV] = d
        try:
            yield d
        finally:
            if before is None:
                os.environ.pop(STATE_ENV, None)
            else:
                os.environ[STATE_ENV] = before


@pytest.fixture(scope="session")
def fly_emergency():
    """The :func:`emergency_flight` helper."""
    return emergency_flight


def differing_fields(a: np.ndarray, b: np.ndarray, skip=()) -> list[str]:
    """Fields of two structured arrays whose bytes differ (so -0.0 != 0.0 and NaN payloads
    count). Whole-array ``tobytes()`` is not usable: the record dtypes are aligned, and numpy
    does not promise to copy the padding between fields."""
    assert a.dtype == b.dtype and a.shape == b.shape
    return [
        n
        for n in a.dtype.names
        if n not in skip
        and np.ascontiguousarray(a[n]).tobytes() != np.ascontiguousarray(b[n]).tobytes()
    ]


@pytest.fixture(scope="session")
def record_diff():
    """The :func:`differing_fields` helper."""
    return differing_fields
