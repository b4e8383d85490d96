"""A campaign against the live fleet: `arena campaign run FILE --backend zenoh [--connect EP]`.

The same campaign file as the lockstep simulator, flown by real vehicle processes over Zenoh in
real time, with the same ground station (arena.ground, arena.stages), the faults injected over
Zenoh and the same metrics (arena.campaign.metrics), written to the same files
(``"backend": "zenoh"`` plus a ``"live"`` block in summary.json). docs/campaigns.md tells how it
is flown and how closely it agrees with the simulator.

- :mod:`.plan`: flights of parallel lanes, and what cannot be flown live.
- :mod:`.vehicles`: the vehicle process of a flight, each vehicle on its trial's draws.
- :mod:`.ground`: the campaign's ground station flying a flight.
- :mod:`.analysis`: the trial clock, the onset, and trials the host disturbed.
- :mod:`.agreement`: tolerances against the simulator.

Everything happens in a private arena ``campaign-<6 hex>`` (its own key prefix, its own mocap
service), so an existing fleet's ground station, mocap and dashboard neither see nor touch the
campaign's vehicles, with ``--connect`` to that fleet's router too. With ``--connect`` only the
router is shared; without it the campaign starts its own on a free loopback port.
"""

from __future__ import annotations

import math
import os
import re
import secrets
import signal
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from arena.campaign import metrics
from arena.campaign.live import vehicles
from arena.campaign.live.agreement import TOLERANCE, agreement, agreement_table
from arena.campaign.live.analysis import analyse, envelope, local_offset
from arena.campaign.live.ground import MOCAP_TIMEOUT, LiveError, TrialGround
from arena.campaign.live.plan import (
    LANE_SPACING,
    MAX_PARALLEL,
    RUNUP,
    check_campaign,
    mocap_noise,
    plan_flights,
)
from arena.campaign.runner import Trial, trials_of
from arena.campaign.spec import Campaign
from arena.processes import Child, Children, arena_argv, wait_port
from channels.args import UsageError

__all__ = [
    "TOLERANCE",
    "LiveError",
    "LiveResult",
    "agreement",
    "agreement_table",
    "check_campaign",
    "envelope",
    "local_offset",
    "run",
]

RETRIES = 2  # a trial the host disturbed is flown again this many times at most


@dataclass
class LiveResult:
    """What arena.campaign.metrics.summarize and fig5.write need of a run (as runner.Result)."""

    campaign: Campaign
    trials: list[Trial]
    rows: list[dict]
    rec: list[np.ndarray]
    batch: Any
    sim_seconds: float  # wall time flying
    info: dict
    flight_log: Path | None = None  # `arena record`'s file of the campaign's arena (--record)
    spans: dict[int, tuple[str, int, int]] | None = None  # trial -> (vid, wall ns of its flight)


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def run(
    c: Campaign,
    ideal_too: bool = False,
    connect: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
    log=sys.stderr,
    max_parallel: int = MAX_PARALLEL,
    on_processes: Callable[[list[int]], None] | None = None,
    state_dir: str | None = None,
    insecure: bool = False,
    record: Path | None = None,
) -> LiveResult:
    """Fly every trial of ``c`` on live vehicles; ``connect`` None: spawn a private router.

    A trial the host disturbed (analysis.disturbed) is flown again, up to ``RETRIES`` times;
    summary.json's ``live`` block lists the retries and any trial still disturbed. Every process
    of the campaign is the user ``campaign`` of the state directory (channels.credentials), unless
    ``insecure``. ``record``: `arena record` records the campaign's arena into that file
    meanwhile, and each trial's flight (its vehicle, the wall time of its flight) is kept in
    ``spans``."""
    from channels import credentials
    from channels import session as zs

    notes = check_campaign(c)
    for n in notes:
        print(f"arena campaign: warning: {n}", file=log, flush=True)
    trials = trials_of(c, ideal_too or c.ideal_too)
    n_first = len(plan_flights(c, trials, max_parallel))
    arena = f"campaign-{secrets.token_hex(3)}"
    logdir = Path(tempfile.mkdtemp(prefix=f"arena-{arena}-"))
    procs = Children(logdir, grace=3.0)
    cred, env, secure = None, None, ["--insecure"] if insecure else []
    if not insecure:
        try:
            store = credentials.ensure(state_dir)
        except (credentials.CredentialError, OSError) as exc:
            raise UsageError(f"credentials: {exc}") from None
        cred = store.for_role("campaign", arena)
        env = {**os.environ, credentials.STATE_ENV: str(store.path.resolve())}
    ground = session = None
    ok = False
    resyncs: dict[str, dict] = {}
    retried: dict[int, list[str]] = {}
    flown: dict[str, dict] = {}
    todo: list[Trial] = []
    first = 0
    spans: dict[int, tuple[str, int, int]] = {}
    rows: list[dict | None] = [None] * len(trials)
    recs: list[np.ndarray | None] = [None] * len(trials)
    onset_t = np.full(len(trials), math.nan)
    onset_pos = np.full((len(trials), 3), math.nan)
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stopped: list[int] = []

    def _on_stop(signum, frame):
        # also remembered: a KeyboardInterrupt raised inside a ctypes callback (numba compiling
        # a kernel) is printed and swallowed; the ground loop raises it again (TrialGround.stopped)
        stopped.append(signum)
        raise KeyboardInterrupt

    t0 = time.perf_counter()
    try:
        for sig in old:
            signal.signal(sig, _on_stop)
        if connect:
            endpoints = list(connect)
        else:
            port = _free_port()
            endpoints = [f"tcp/127.0.0.1:{port}"]
            router = arena_argv("router", "--listen", endpoints[0], *secure)
            procs.start(Child("router", router, env=env))
            if not wait_port("127.0.0.1", port, 15.0):
                raise LiveError("the router did not open its port\n" + procs.log("router"))
        try:
            session = zs.open_session(connect=endpoints, timeout_ms=5000, credential=cred)
        except Exception as exc:  # zenoh.ZError: nobody answers there
            if connect:
                raise UsageError(
                    f"--connect {','.join(endpoints)}: no router answers "
                    f"({str(exc).splitlines()[0][:80]})"
                ) from None
            raise
        ep = ",".join(endpoints)
        pos_noise, att_noise = mocap_noise(c)
        noise = ["--model", f"mocap_pos_noise={pos_noise!r}"]
        noise += ["--model", f"mocap_att_noise_deg={att_noise!r}"]
        mocap = arena_argv("mocap", *noise, "--connect", ep, "--arena", arena, *secure)
        procs.start(Child("mocap", mocap, env=env))
        recorder = None
        if record is not None:
            recorder = _start_recorder(procs, record, ep, arena, secure, env)
        ground = TrialGround(c, session, arena, stopped=lambda: bool(stopped))
        todo = list(trials)
        for attempt in range(RETRIES + 1):
            if not todo:
                break
            flights = plan_flights(c, todo, max_parallel, first)
            first += len(flights)
            again: list[Trial] = []
            for fl in flights:
                spec = vehicles.write_spec(
                    logdir / f"vehicles-{fl.index}.json", c, fl, endpoints, arena, insecure
                )
                child = procs.start(Child(f"vehicles-{fl.index}", vehicles.argv(spec), env=env))
                if on_processes is not None:
                    on_processes(procs.pids())

                def prog(frac, k=fl.index, a=attempt):
                    if progress is not None and a == 0:  # first attempt: flights 0..n_first-1
                        progress(min(0.999, (k + frac) / max(n_first, 1)))

                t_fly = time.time_ns()
                ground.fly(fl, procs, child, prog)
                procs.stop(child)
                for lane in fl.lanes:
                    spans[lane.trial.index] = (lane.vid, t_fly, time.time_ns())
                m = re.search(r"(\d+) late \(([\d.]+) %\), (\d+) resyncs", procs.log(child.name))
                if m:
                    resyncs[child.name] = {
                        "late_percent": float(m.group(2)),
                        "resyncs": int(m.group(3)),
                    }
                for lane in fl.lanes:
                    i = lane.trial.index
                    measured, why = analyse(c, fl, lane)
                    rows[i], recs[i] = metrics.row(measured), measured.rec
                    onset_t[i], onset_pos[i] = measured.t_onset, measured.onset_pos
                    flown[lane.vid] = {
                        "case": lane.trial.case,
                        "trial": lane.trial.trial,
                        "late_steps": lane.late - lane.late0,
                        "late_steps_at_onset": lane.late_at_onset,
                        "truth_latency_ms": [round(x, 3) for x in lane.latency_ms],
                    }
                    if why:
                        retried.setdefault(i, []).append(f"{lane.vid}: {why}")
                        again.append(lane.trial)
                        print(
                            f"arena campaign: {lane.trial.case} trial {lane.trial.trial} "
                            f"disturbed ({why})"
                            + ("; flying it again" if attempt < RETRIES else ""),
                            file=log,
                            flush=True,
                        )
            todo = again
        if stopped:
            raise KeyboardInterrupt
        if recorder is not None:
            _stop_recorder(procs, recorder)
        if progress is not None:
            progress(1.0)
        ok = True
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        if ground is not None:
            ground.close()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        procs.close()
        if ok:
            for f in logdir.iterdir():
                f.unlink()
            logdir.rmdir()
        else:
            print(f"arena campaign: live process logs kept in {logdir}", file=log, flush=True)
    info = {
        "arena": arena,
        "connect": None if not connect else list(connect),
        "spawned_router": not connect,
        "batches": first,
        "max_parallel": max_parallel,
        "runup_s": RUNUP,
        "lane_spacing_m": LANE_SPACING,
        "mocap_timeout_s": MOCAP_TIMEOUT,
        "retries": RETRIES,
        "retried": {str(k): v for k, v in sorted(retried.items())},
        "still_disturbed": sorted(t.index for t in todo),
        "vehicle_processes": resyncs,
        "vehicles": flown,
        "ground_loop_max_gap_ms": None if ground is None else round(1e3 * ground.max_gap, 1),
        # what the vehicles flew: the campaign's own vehicle processes (with --connect too: the
        # fleet's vehicles, and whatever model they were started with, take no part)
        "vehicle_model": "each trial's: [vehicle] (ideal trials: the ideal vehicle) with the "
        "simulator's draws of gyro bias and thrust factors for its seed",
        "mocap_noise": dict(zip(("pos_m", "att_deg"), mocap_noise(c), strict=True)),
        "notes": notes,
    }
    return LiveResult(
        c,
        trials,
        rows,
        recs,
        SimpleNamespace(sim={"t_onset": onset_t, "onset_pos": onset_pos}),
        time.perf_counter() - t0,
        info,
        flight_log=record,
        spans=spans if record is not None else None,
    )


RECORDER_READY = 15.0  # s for `arena record` to subscribe before the first flight


def _start_recorder(procs: Children, path: Path, ep: str, arena: str, secure, env) -> Child:
    """`arena record` on the campaign's arena, subscribed before anything flies."""
    argv = arena_argv("record", "--out", str(path), "--connect", ep, "--arena", arena, *secure)
    child = procs.start(Child("recorder", argv, env=env))
    deadline = time.monotonic() + RECORDER_READY
    while "recording arena" not in procs.log("recorder"):
        if child.exited() is not None or time.monotonic() > deadline:
            raise LiveError("the recorder did not start\n" + procs.log("recorder"))
        time.sleep(0.05)
    return child


def _stop_recorder(procs: Children, child: Child) -> None:
    """SIGTERM: the recorder finishes its file (summary, index) and says what it wrote."""
    rc = procs.stop(child)
    if rc != 0 or "arena record:" not in procs.log("recorder").split("recording arena")[-1]:
        raise LiveError("the recorder did not finish its file\n" + procs.log("recorder"))
