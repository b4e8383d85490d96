"""Shared set-up for the model tests.

Numba cache: every kernel is compiled with ``cache=True``, and numba invalidates a cached kernel
only when *its own* source file changes, not when a function it calls (in another file) or a
module constant it froze does. A test run against a stale arena/sim.py kernel would keep testing
the old estimator after a fix in vehicle/estimator.py. So the tests compile into a cache
directory keyed by a digest of the model sources (see _source_digest): unchanged sources reuse
it, an edit to any of them starts a fresh one (a cold compile costs ~15 s of CPU; each directory
holds ~3 MB under the system temp dir). This must run before numba is imported, which is why it
sits at the top of conftest.py.
"""

from __future__ import annotations

import hashlib
import math
import os
import pathlib
import tempfile

_ROOT = pathlib.Path(__file__).resolve().parents[1]


# modules whose constants the kernels freeze at compile time without defining a kernel themselves
_CONSTANTS = ("vehicle/hummingbird.py", "vehicle/phases.py", "vehicle/records.py")
_CONSTANTS += ("channels/messages.py",)


def _source_digest() -> str:
    """Digest of every model source that can end up inside a compiled kernel: the files that
    define kernels (they mention ``jit``) and the constant modules above. Process, transport and
    dashboard code does not count, so editing it does not force a recompile."""
    h = hashlib.sha256()
    for pkg in ("vehicle", "arena", "mocap", "channels"):
        for p in sorted((_ROOT / pkg).glob("*.py")):
            text = p.read_bytes()
            if b"jit" in text or f"{pkg}/{p.name}" in _CONSTANTS:
                h.update(p.name.encode())
                h.update(text)
    return h.hexdigest()[:16]


os.environ.setdefault(
    "NUMBA_CACHE_DIR",
    os.path.join(tempfile.gettempdir(), f"zenoh-arena-numba-{_source_digest()}"),
)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from vehicle import firmware, onboard, plant  # noqa: E402
from vehicle import hummingbird as hb  # noqa: E402
from vehicle.rotation import euler_to_quat, quat_to_euler  # noqa: E402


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
