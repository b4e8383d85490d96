"""The ground station's comparisons that are decided without their library calls when the outcome
is certain (arena.offboard._beyond, arena.stages.lost_control) give the outcome of the full
computation for every input: the simulator's bytes must not depend on them.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from arena import missions, offboard, stages


@nb.njit
def _beyond_mismatches(a, limit) -> int:
    bad = 0
    for i in range(a.size):
        if offboard._beyond(a[i], limit[i]) != (abs(offboard._wrap(a[i])) > limit[i]):
            bad += 1
    return bad


def test_beyond_is_the_wrapped_comparison():
    rng = np.random.default_rng(3)
    n = 200_000
    for scale in (1e-3, 1e-2, 1.0, 3.5, 10.0):
        limit = rng.uniform(0.0, scale, n)
        a = rng.uniform(-scale, scale, n)
        # at the limit and a hair either side of it, where the shortcut hands over
        near = limit * (1.0 + rng.uniform(-1e-8, 1e-8, n)) * rng.choice([-1.0, 1.0], n)
        for x in (a, near, np.nextafter(limit, 1.0), np.nextafter(limit, 0.0), limit):
            assert _beyond_mismatches(x, limit) == 0
    odd = np.array([math.nan, math.inf, -math.inf, math.pi, -math.pi, 3.0, -3.0, 2.9999999, 0.0])
    assert _beyond_mismatches(odd, np.full(odd.size, 2.5e-3)) == 0


def _lost_by_formula(gp, ob, mi) -> bool:
    v = math.sqrt(ob["vel"][0] ** 2 + ob["vel"][1] ** 2 + ob["vel"][2] ** 2)
    return not stages.inside(gp, ob) or v > stages.asked_speed(gp, mi) + gp["speed_margin"]


def test_lost_control_is_its_formula():
    rng = np.random.default_rng(4)
    gp = stages.GROUND_PARAMS.new(1, task=stages.TRIAL, velocity=(1.0, 0.0, 0.0))[0]
    ob, _, mi = (r[0] for r in offboard.new(1))
    mi["kind"] = missions.LINE
    mi["v"] = (0.5, 0.2, 0.0)
    bound = max(gp["takeoff_speed"], gp["land_speed"]) + gp["speed_margin"]
    for _ in range(20_000):
        # speeds about the margin and about the shortcut's own bound, sqrt(3) max |v_i|
        scale = rng.choice([bound, bound / math.sqrt(3.0), 1.0, 20.0])
        ob["vel"] = rng.uniform(-1.0, 1.0, 3) * scale
        ob["pos"] = rng.uniform(-6.0, 6.0, 3)
        assert stages.lost_control(gp, ob, mi) == _lost_by_formula(gp, ob, mi)
    ob["pos"] = (0.0, 0.0, 1.0)
    for vel in ((math.nan, 0.0, 0.0), (math.inf, 0.0, 0.0), (bound, 0.0, 0.0), (0.0, 0.0, 0.0)):
        ob["vel"] = vel
        assert stages.lost_control(gp, ob, mi) == _lost_by_formula(gp, ob, mi)
