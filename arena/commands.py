"""`arena` subcommands of the live fleet: router, vehicle, mocap, offboard, inject, status, up.

Each is a thin shell over its module (arena.vehicle_process, mocap.service, arena.ground,
channels.faults, arena.launcher); the sessions connect to an explicit endpoint, multicast
scouting off, loopback by default.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

from channels.args import (
    CONNECT_ENV,
    DEFAULT_ENDPOINT,
    UsageError,
    add_access_options,
    arena_name,
    credential,
    default_connect,
    endpoints,
    vehicle_id,
)

_usage = UsageError
_endpoints = endpoints
_arena_name = arena_name


def _tool_session(args, role: str):
    """A short-lived client session for a CLI tool of ``role``: a one-line error if no router
    answers (or it refuses the credential)."""
    import zenoh

    from channels import session as zs

    eps = _endpoints(args.connect, "connect")
    cred = credential(args, role)
    try:
        return zs.open_session(connect=eps, timeout_ms=3000, credential=cred)
    except zenoh.ZError:
        raise RouterUnreachable(unreachable(eps, cred)) from None


def unreachable(eps: list[str], cred) -> str:
    """The one line for a session that could not open."""
    also = (
        f" or it refused the credential {cred.user!r}"
        if cred is not None
        else " (or it admits only users with credentials: leave out --insecure)"
    )
    return f"no router answers on {', '.join(eps)}{also}"


class RouterUnreachable(Exception):
    pass


def _reports_router(func):
    """Exit 1 with one line (not a traceback) when the router cannot be reached."""
    import functools

    @functools.wraps(func)
    def wrapper(args):
        import zenoh

        try:
            return func(args)
        except RouterUnreachable as exc:
            print(f"arena {args.command}: error: {exc}", file=sys.stderr)
        except zenoh.ZError as exc:
            first = str(exc).split(" at ")[0]
            print(f"arena {args.command}: error: {first}", file=sys.stderr)
        return 1

    return wrapper


def _common(p, connect: bool = True) -> None:
    if connect:
        p.add_argument(
            "--connect",
            default=default_connect(),
            metavar="ENDPOINT",
            help=f"router endpoint (default ${CONNECT_ENV}, else {DEFAULT_ENDPOINT})",
        )
    p.add_argument("--arena", default="fma", help="arena name, the key prefix (default fma)")
    add_access_options(p)


# ------------------------------------------------------------------------------------- router


def cmd_router(args) -> int:
    from channels import credentials
    from channels.runtime import realtime, rt_priority
    from channels.session import run_router

    listen = _endpoints(args.listen, "listen") or [DEFAULT_ENDPOINT]
    connect = _endpoints(args.connect, "connect")
    store = None
    if args.insecure:
        print("arena router: warning: --insecure: any client may connect and do anything",
              file=sys.stderr, flush=True)  # fmt: skip
    else:
        try:
            store = credentials.ensure(args.state_dir)
        except (credentials.CredentialError, OSError) as exc:
            raise _usage(f"--state-dir: {exc}") from None
    # every command crosses the router: its threads run under SCHED_FIFO at the priority of the
    # other processes' Zenoh threads, so a command is not queued behind ordinary work
    sched = realtime(rt_priority() // 2)
    also = f", linking to {', '.join(connect)}" if connect else ""
    who = "anyone" if store is None else f"{len(store.users)} users of {store.path}"
    print(
        f"arena router: listening on {', '.join(listen)}{also} ({sched}), admitting {who}",
        file=sys.stderr,
        flush=True,
    )
    run_router(listen, connect=connect or None, store=store)
    return 0


# ------------------------------------------------------------------------------------ vehicle


@_reports_router
def cmd_vehicle(args) -> int:
    from arena import vehicle_process
    from channels.identity import auto_id, hosted_ids
    from vehicle.errormodel import draw_fleet

    try:
        first = auto_id() if args.id == "auto" else args.id
    except ValueError as exc:  # a bad ARENA_ID_OFFSET
        raise _usage(f"--id auto: {exc}") from None
    vehicle_id(first)
    if not 1 <= args.count <= 1000:
        raise _usage(f"--count must be in 1..1000, got {args.count}")
    ids = hosted_ids(first, args.count)
    for i in ids:
        vehicle_id(i, "derived id")
    connect = _endpoints(args.connect, "connect")
    fwp = {}
    if args.cmd_timeout is not None:
        if not 0.005 <= args.cmd_timeout <= 2.0:
            raise _usage(f"--cmd-timeout must be in 0.005..2 s, got {args.cmd_timeout}")
        fwp["cmd_timeout"] = args.cmd_timeout
    fwp.update(_firmware(args.firmware))
    draws = draw_fleet(ids, _model(args.model), _seed(args.seed))
    return vehicle_process.run(
        ids,
        connect,
        _arena_name(args.arena),
        duration=args.duration,
        firmware_params=fwp,
        draws=draws,
        credential=credential(args, "vehicle", ids),
    )


def _firmware(profile: str) -> dict:
    """FIRMWARE_PARAMS fields of a --firmware profile (argparse has checked the name)."""
    from vehicle.config import Firmware, firmware_fields

    return {k: v for k, v in firmware_fields(Firmware(), profile).items() if k != "cmd_timeout"}


def _firmware_option(p) -> None:
    from vehicle.config import PROFILES

    p.add_argument(
        "--firmware",
        choices=PROFILES,
        default="paper",
        help="firmware profile: paper (Sec. IV as written, default) or aided (accelerometer, "
        "drag observer, thrust feedback, soft landing, learning; docs/model.md)",
    )


def _model(items: list[str] | None):
    """The ``--model`` items as a vehicle.config.Vehicle; a bad one is one UsageError line."""
    from vehicle import config

    try:
        return config.parse(items)
    except config.ModelError as exc:
        raise _usage(str(exc)) from None


def _seed(seed: int) -> int:
    if not 0 <= seed < 2**63:
        raise _usage(f"--seed must be in 0..2^63-1, got {seed}")
    return seed


def _model_option(p, seed: bool = False) -> None:
    p.add_argument(
        "--model",
        action="append",
        metavar="FILE.toml|KEY=VALUE",
        help="plant error model: a TOML file's [vehicle] table (a campaign file will do) and/or "
        "KEY=VALUE of that table (repeatable, later wins); default the ideal vehicle",
    )
    if seed:
        p.add_argument(
            "--seed",
            type=int,
            default=0,
            help="seeds each vehicle's draw of gyro bias and thrust factors, with its id",
        )


# -------------------------------------------------------------------------------------- mocap


@_reports_router
def cmd_mocap(args) -> int:
    from mocap import service

    if not 1.0 <= args.rate <= 2000.0:
        raise _usage(f"--rate must be in 1..2000 Hz, got {args.rate}")
    model = _model(args.model) if args.model else None
    if model is not None:
        print(
            f"arena mocap: noise {model.mocap_pos_noise:g} m, {model.mocap_att_noise_deg:g} deg"
            " (--model)",
            file=sys.stderr,
            flush=True,
        )
    return service.run(
        _endpoints(args.connect, "connect"),
        _arena_name(args.arena),
        rate_hz=args.rate,
        duration=args.duration,
        model=model,
        credential=credential(args, "mocap"),
    )


# ----------------------------------------------------------------------------------- offboard


@_reports_router
def cmd_offboard(args) -> int:
    from arena import ground, ground_process

    if not 0.2 <= args.height <= 5.0:
        raise _usage(f"--height must be in 0.2..5 m, got {args.height}")
    if not 0.0 <= args.speed <= 5.0:
        raise _usage(f"--speed must be in 0..5 m/s, got {args.speed}")
    if not 0.1 <= args.length <= 4.0:
        raise _usage(f"--length must be in 0.1..4 m, got {args.length}")
    if not 0.1 <= args.radius <= 3.0:
        raise _usage(f"--radius must be in 0.1..3 m, got {args.radius}")
    if not 0.005 <= args.mocap_timeout <= 1.0:
        raise _usage(f"--mocap-timeout must be in 0.005..1 s, got {args.mocap_timeout}")
    spec = ground.MissionSpec(
        feedforward=_model(args.model).feedforward(),
        mocap_timeout=args.mocap_timeout,
        kind=args.mission,
        height=args.height,
        speed=args.speed,
        radius=args.radius,
        length=args.length,
        retakeoff=not args.no_retakeoff,
    )
    return ground_process.run(
        _endpoints(args.connect, "connect"),
        _arena_name(args.arena),
        spec,
        duration=args.duration,
        credential=credential(args, "ground"),
        ground=vehicle_id(args.id, "--id") if args.id else None,
        take_over=args.take_over,
    )


# ------------------------------------------------------------------------------------- inject


@_reports_router
def cmd_inject(args) -> int:
    from channels import fault_board, faults

    arena = _arena_name(args.arena)
    kind = faults.from_cli(args.kind)
    target = args.target or ""
    if kind == "list":
        s = _tool_session(args, "operator")
        try:
            fl = fault_board.fetch_faults(s, arena, timeout=1.0)
        finally:
            s.close()
        if not fl:
            print("no active faults")
        for f in sorted(fl, key=lambda f: f.t):
            left = f.t + f.duration - time.time()
            print(
                f"{f.id}  {faults.cli_name(f.kind):<13} {f.target or 'all':<8} "
                f"{'until cleared' if math.isinf(f.duration) else f'{left:.1f} s left'}"
                f"  ({f.source})"
            )
        return 0
    try:
        if kind == "clear":
            # `clear` | `clear v03` | `clear occlude [v03]` | `clear --fault-id ID`
            ck, ct = "", target
            if faults.from_cli(target) in faults.KINDS:
                ck, ct = faults.from_cli(target), args.extra or ""
            ev = faults.make_clear(ck, ct, args.fault_id or "", source=args.source)
        else:
            if args.extra:
                raise faults.BadFault(f"unexpected argument {args.extra!r}")
            ev = faults.make_fault(
                kind,
                target,
                args.duration,
                delay=(args.ms or 0.0) / 1000.0,
                jitter=(args.jitter_ms or 0.0) / 1000.0,
                loss=args.p or 0.0,
                link=args.link,
                source=args.source,
            )
    except faults.BadFault as exc:
        raise _usage(str(exc)) from None
    s = _tool_session(args, "operator")
    try:
        if isinstance(ev, faults.Fault) and ev.target:
            from channels import keys
            from channels import session as zs

            if not zs.alive_keys(s, keys.alive(arena, "vehicle", ev.target), 1.0):
                raise _usage(f"no vehicle {ev.target!r} is alive in arena {arena}")
        heard = fault_board.publish(s, arena, ev, wait=2.0)  # wait for the routes, then put
        time.sleep(0.05)
    finally:
        s.close()
    if not heard:
        print("arena inject: warning: no service is listening for faults", file=sys.stderr)
    if isinstance(ev, faults.Fault):
        span = "until cleared" if math.isinf(ev.duration) else f"for {ev.duration:g} s"
        print(f"fault {ev.id}: {faults.cli_name(ev.kind)} {ev.target or 'all'} {span}")
    else:
        what = (faults.cli_name(ev.kind), ev.target, ev.id)
        print("cleared " + (" ".join(x for x in what if x) or "all faults"))
    return 0


# ------------------------------------------------------------------------------------- status


def fleet_status(session, arena: str, listen_s: float = 0.3) -> list[dict]:
    """Vehicles alive (liveliness), each with its latest telemetry: heard within ``listen_s``, or
    sooner once every live vehicle has been heard (telemetry comes at >= 30 Hz)."""
    import zenoh

    from channels import keys
    from channels import messages as msg

    sub = session.declare_subscriber(
        keys.batch(arena, "*", "telemetry"), zenoh.handlers.RingChannel(4096)
    )
    ids = set()
    for rep in session.liveliness().get(keys.alive(arena, "vehicle", "*"), timeout=1.0):
        if rep.ok is not None:
            try:
                role, vid = keys.parse_alive(rep.ok.key_expr)
            except ValueError:
                continue
            ids.add(vid)
    # from the liveliness answer on, which can take longer than listen_s on a loaded host
    t_end = time.monotonic() + listen_s
    latest: dict[str, msg.Telemetry] = {}
    while True:
        while (s := sub.try_recv()) is not None:
            try:
                rows = msg.decode(s.payload.to_bytes(), msg.TelemetryBatch).rows
            except msg.RejectedMessage:
                continue
            for t in rows:
                if t.id not in latest or t.seq > latest[t.id].seq:
                    latest[t.id] = t
        if ids <= latest.keys() or time.monotonic() >= t_end:
            break
        time.sleep(0.005)
    sub.undeclare()
    return [dict(id=vid, telemetry=latest.get(vid)) for vid in sorted(ids)]


def _fmt_age(a: float) -> str:
    return "-" if not math.isfinite(a) else f"{a * 1000:.0f} ms" if a < 10 else f"{a:.0f} s"


SILENT_REASONS = frozenset({"none", "cause_cleared"})
"""Reasons of a last transition that say nothing about the vehicle now (the table shows "-")."""


def shown_reason(reason: str) -> str:
    """The reason column of `arena status`: why the vehicle is where it is, or "-"."""
    return "-" if reason in SILENT_REASONS else reason


def shown_owner(t) -> str:
    """The owner column: the ground station whose lease the vehicle obeys, with the lease's
    epoch (leases granted since power-on), or "-"."""
    return f"{t.owner}#{t.lease_epoch}" if t.owner else "-"


def late_fraction(t) -> float:
    """The share of its process's 800 Hz steps that ran late since it started, 0..1."""
    return t.late_steps / t.steps if t.steps > 0 else 0.0


def _fmt_ms(v: float) -> str:
    return f"{v:.2f}" if math.isfinite(v) else "-"


def format_status(rows: list[dict]) -> str:
    head = (
        f"{'id':<10} {'phase':<16} {'reason':<16} {'owner':<12} {'firmware':<9} {'cmd age':>9} "
        f"{'upd age':>9} {'late':>7} {'cmd ms':>7}  position"
    )
    lines = [head]
    for r in rows:
        t = r["telemetry"]
        if t is None:
            lines.append(f"{r['id']:<10} {'(no telemetry)':<16}")
            continue
        lines.append(
            f"{r['id']:<10} {t.phase:<16} {shown_reason(t.reason):<16} {shown_owner(t):<12} "
            f"{t.firmware:<9} {_fmt_age(t.cmd_age):>9} {_fmt_age(t.update_age):>9} "
            f"{100.0 * late_fraction(t):>6.2f}% {_fmt_ms(t.cmd_latency_ms):>7}  "
            f"({t.x:+.2f}, {t.y:+.2f}, {t.z:+.2f})"
        )
    return "\n".join(lines)


@_reports_router
def cmd_record(args) -> int:
    import time

    from arena import recorder

    ids = None
    if args.vehicles:
        ids = [vehicle_id(v.strip()) for v in args.vehicles.split(",") if v.strip()]
    arena = _arena_name(args.arena)
    out = args.out or time.strftime(f"arena-{arena}-%Y%m%d-%H%M%S.mcap", time.gmtime())
    if not out.endswith(".mcap"):
        raise _usage(f"--out {out}: a recording is a .mcap file")
    if args.duration < 0:
        raise _usage(f"--duration must be >= 0, got {args.duration}")
    cred = credential(args, "recorder")
    return recorder.run(
        _endpoints(args.connect, "connect"), arena, out, ids, args.duration, credential=cred
    )


@_reports_router
def cmd_replay(args) -> int:
    import math

    from arena import replay

    if not 0.01 <= args.rate <= 100.0:
        raise _usage(f"--rate must be in 0.01..100, got {args.rate}")
    t_to = math.inf if args.to is None else args.to
    if not 0.0 <= args.from_ < t_to:
        raise _usage(f"--from {args.from_:g} must be >= 0 and before --to")
    if args.trial is not None and args.trial < 0:
        raise _usage(f"--trial must be >= 0, got {args.trial}")
    _, f = replay.open_recording(args.file)  # a bad file: one line, before any session
    f.close()
    if args.arena is not None and not args.arena.startswith(replay.PREFIX):
        raise _usage(f"--arena {args.arena}: a replay's arena must start with {replay.PREFIX!r}")
    cred = credential(argparse.Namespace(**{**vars(args), "arena": replay.PREFIX}), "replay")
    return replay.run(
        args.file, _endpoints(args.connect, "connect"), args.arena, args.rate, args.loop,
        args.from_, t_to, args.trial, credential=cred,
    )  # fmt: skip


@_reports_router
def cmd_status(args) -> int:
    s = _tool_session(args, "observer")
    try:
        rows = fleet_status(s, _arena_name(args.arena))
    finally:
        s.close()
    if args.json:
        import json

        out = []
        for r in rows:
            t = r["telemetry"]
            d = {"id": r["id"]}
            if t is not None:
                d.update(
                    phase=t.phase,
                    reason=t.reason,
                    owner=t.owner or None,
                    lease_epoch=t.lease_epoch,
                    firmware=t.firmware,
                    cmd_age=t.cmd_age,
                    update_age=t.update_age,
                    late_fraction=late_fraction(t),
                    cmd_latency_ms=t.cmd_latency_ms,
                    x=t.x,
                    y=t.y,
                    z=t.z,
                )
                d = {
                    k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in d.items()
                }
            out.append(d)
        print(json.dumps(out))
    else:
        print(format_status(rows) if rows else "no vehicles alive")
    return 0


# ----------------------------------------------------------------------------------------- up


def cmd_up(args) -> int:
    from arena import launcher

    if not 0 <= args.vehicles <= 200:
        raise _usage(f"--vehicles must be in 0..200, got {args.vehicles}")
    if not 1 <= args.router_port <= 65535:
        raise _usage(f"--router-port must be in 1..65535, got {args.router_port}")
    if not 1 <= args.dashboard_port <= 65535:
        raise _usage(f"--dashboard-port must be in 1..65535, got {args.dashboard_port}")
    if not 0.0 <= args.speed <= 5.0:
        raise _usage(f"--speed must be in 0..5 m/s, got {args.speed}")
    if args.per_process < 0:
        raise _usage(f"--per-process must be >= 0, got {args.per_process}")
    if args.record is not None:
        try:
            os.makedirs(args.record, exist_ok=True)
        except OSError as exc:
            raise _usage(f"--record {args.record}: cannot make it: {exc.strerror or exc}") from None
    from channels.runtime import rt_priority

    try:
        rt_priority()  # every child reads it: one line here, not a traceback from each
    except ValueError as exc:
        raise _usage(str(exc)) from None
    _model(args.model)  # refuse a bad model before anything starts
    return launcher.up(
        model=args.model or [],
        seed=_seed(args.seed),
        vehicles=args.vehicles,
        router_port=args.router_port,
        arena=_arena_name(args.arena),
        mission=args.mission,
        speed=args.speed,
        per_process=args.per_process,
        dashboard=not args.no_dashboard,
        duration=args.duration,
        dashboard_port=args.dashboard_port,
        state_dir=None if args.insecure else args.state_dir,
        insecure=args.insecure,
        firmware=args.firmware,
        record=args.record,
        restart=not args.no_restart,
    )


def cmd_credentials(args) -> int:
    from channels import credentials
    from channels.identity import hosted_ids

    hosts = []
    for item in args.host or []:
        first, _, count = item.partition(":")
        vehicle_id(first, "--host")
        if not count.isdigit() or not 1 <= int(count) <= 1000:
            raise _usage(f"--host {item!r}: expected FIRST:COUNT, e.g. v01:16")
        hosts.append(hosted_ids(first, int(count)))
    try:
        store = credentials.ensure(args.state_dir, hosts)
    except (credentials.CredentialError, OSError) as exc:
        raise _usage(f"--state-dir: {exc}") from None
    if args.zenohd:
        from channels.session import zenohd_config

        path = store.path / "zenohd.json5"
        credentials.write_private(path, zenohd_config(store, _endpoints(args.zenohd, "zenohd")))
        print(f"zenohd configuration in {path} (zenohd -c {path})")
    print(f"{len(store.users)} users in {store.path} (passwords in users.json, owner-only)")
    for c in sorted(store.users.values(), key=lambda c: (c.role, c.user)):
        ids = f"  {c.ids[0]}..{c.ids[-1]}" if len(c.ids) > 1 else ""
        print(f"  {c.role:<9} {c.user}{ids}")
    return 0


def cmd_compile(args) -> int:
    from arena import launcher

    dt = launcher.compile_kernels()
    print(f"arena compile: done in {dt:.1f} s", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ register


def register(sub) -> None:
    p = sub.add_parser("router", help="run a Zenoh router (no zenohd needed)")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, e.g. {DEFAULT_ENDPOINT} (repeatable)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to link to, e.g. the ground station's on a second host (repeatable;"
        " retried until it answers)",
    )
    add_access_options(p)
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("vehicle", help="run simulated vehicle(s) in real time at 800 Hz")
    p.add_argument("--id", default="v01", help="vehicle id, or 'auto' (from the container host)")
    p.add_argument("--count", type=int, default=1, help="host K vehicles: ids follow --id")
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=None,
        metavar="S",
        help="command-channel timeout of the firmware, s (default 0.05, FIRMWARE_PARAMS)",
    )
    p.add_argument("--duration", type=float, default=0.0, help="stop after S s (0: run on)")
    _model_option(p, seed=True)
    _firmware_option(p)
    _common(p)
    p.set_defaults(func=cmd_vehicle)

    p = sub.add_parser("mocap", help="run the motion-capture service (200 Hz poses)")
    p.add_argument("--rate", type=float, default=200.0, help="frames per second")
    p.add_argument("--duration", type=float, default=0.0)
    _model_option(p)
    _common(p)
    p.set_defaults(func=cmd_mocap)

    p = sub.add_parser("offboard", help="run the ground station (estimator + controller)")
    p.add_argument(
        "--mission",
        choices=("hover", "circle", "line"),
        default="hover",
        help="hover grid (default), circles or shuttle lines",
    )
    p.add_argument("--speed", type=float, default=1.0, help="m/s on circles / lines")
    p.add_argument("--height", type=float, default=1.0, help="flight height, m")
    p.add_argument("--radius", type=float, default=0.6, help="circle radius, m")
    p.add_argument("--length", type=float, default=1.0, help="line length, m")
    p.add_argument(
        "--no-retakeoff", action="store_true", help="stay on the floor after an emergency landing"
    )
    p.add_argument(
        "--mocap-timeout",
        type=float,
        default=0.05,
        metavar="S",
        help="no frame for S s: mocap lost, commands carry the flag (default 0.05; sim 0.02)",
    )
    p.add_argument(
        "--id",
        default=None,
        help="this ground station's id (default ground; ground-<pid> when taking over)",
    )
    p.add_argument(
        "--take-over",
        action="store_true",
        help="take every vehicle from the ground station that owns it now",
    )
    p.add_argument("--duration", type=float, default=0.0)
    _model_option(p)
    _common(p)
    p.set_defaults(func=cmd_offboard)

    p = sub.add_parser(
        "inject",
        help="inject or clear a fault",
        description="kinds: mocap-outage, mocap-crash, occlusion ID, command-loss ID, "
        "data-loss ID, latency ID --ms M, loss ID --p P, kill ID; clear [KIND] [ID]; list",
    )
    from channels.faults import KINDS, cli_name

    p.add_argument("kind", choices=(*(cli_name(k) for k in KINDS), "clear", "list"))
    p.add_argument("target", nargs="?", default="", help="vehicle id (or, for clear, a kind)")
    p.add_argument("extra", nargs="?", default="", help="for clear KIND ID: the id")
    p.add_argument(
        "--for",
        dest="duration",
        type=float,
        default=None,
        metavar="S",
        help="duration, s (default: until cleared)",
    )
    p.add_argument("--ms", type=float, default=None, help="latency: added delay, ms")
    p.add_argument("--jitter-ms", type=float, default=None, help="latency: jitter, ms")
    p.add_argument("--p", type=float, default=None, help="loss: drop probability")
    p.add_argument(
        "--link",
        choices=("cmd", "data", "both"),
        default="cmd",
        help="latency / loss: which link (default cmd)",
    )
    p.add_argument("--fault-id", default="", help="clear: one fault by id")
    p.add_argument("--source", choices=("cli", "dashboard", "campaign", "test"), default="cli")
    _common(p)
    p.set_defaults(func=cmd_inject)

    p = sub.add_parser(
        "record", help="record the arena into an MCAP file until Ctrl-C (opens in Foxglove)"
    )
    p.add_argument("--out", metavar="FILE.mcap", default=None,
                   help="the recording (default arena-<arena>-<UTC time>.mcap here)")  # fmt: skip
    p.add_argument("--vehicles", metavar="v01,v02", default=None, help="only these vehicles")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S s (0: Ctrl-C)")
    _common(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser(
        "replay", help="republish a recording onto a private arena (replay-<name>), in time"
    )
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--rate", type=float, default=1.0, help="speed, x real time (default 1)")
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--from", dest="from_", type=float, default=0.0, metavar="T",
                   help="start T s into the recording")  # fmt: skip
    p.add_argument("--to", type=float, default=None, metavar="T", help="stop T s into it")
    p.add_argument("--trial", type=int, default=None, metavar="N",
                   help="a campaign recording's trial N (its row in trials.csv)")  # fmt: skip
    p.add_argument(
        "--connect",
        default=default_connect(),
        metavar="ENDPOINT",
        help=f"router endpoint (default ${CONNECT_ENV}, else {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--arena", default=None,
                   help="the replay arena (default replay-<recorded arena>)")  # fmt: skip
    add_access_options(p)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("status", help="table of live vehicles (liveliness + telemetry)")
    p.add_argument("--json", action="store_true")
    _common(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser(
        "up",
        help="the whole arena: router, mocap, ground station, N vehicles, dashboard; supervised",
        description="Start an embedded Zenoh router on loopback, the mocap service, the ground "
        "station, N vehicles and the browser dashboard, as separate processes; report when every "
        "vehicle flies; Ctrl-C stops them all.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--vehicles", type=int, default=6, metavar="N", help="vehicles to fly, 0..200")
    p.add_argument(
        "--router-port",
        type=int,
        default=7447,
        metavar="PORT",
        help="loopback port of the embedded Zenoh router (every process connects to it)",
    )
    p.add_argument(
        "--mission",
        choices=("hover", "circle", "line"),
        default="circle",
        help="what every vehicle flies about its pad",
    )
    p.add_argument("--speed", type=float, default=1.0, help="m/s along circles and lines")
    p.add_argument(
        "--per-process",
        type=int,
        default=0,
        metavar="K",
        help="vehicles hosted per process (0: one each up to 8, then spread over 4 processes)",
    )
    p.add_argument("--no-dashboard", action="store_true", help="do not start the dashboard")
    p.add_argument(
        "--dashboard-port", type=int, default=8080, metavar="PORT", help="dashboard HTTP port"
    )
    p.add_argument(
        "--duration", type=float, default=0.0, metavar="S", help="stop after S s (0: Ctrl-C)"
    )
    p.add_argument("--arena", default="fma", help="arena name, the key prefix")
    p.add_argument(
        "--no-restart",
        action="store_true",
        help="report a child that dies, do not start it again",
    )
    _model_option(p, seed=True)
    _firmware_option(p)
    p.add_argument(
        "--record",
        metavar="DIR",
        default=None,
        help="run `arena record` beside the fleet, into DIR/arena-<arena>-<UTC time>.mcap",
    )
    add_access_options(p)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser(
        "credentials",
        help="create the arena's users (on first use) and list them",
        description="Create the users of every role in the state directory if they are missing "
        "(`arena up` does so itself), add vehicle hosts, and list them (never the passwords). "
        "A router knows the users it was started with.",
    )
    p.add_argument(
        "--host",
        action="append",
        metavar="FIRST:COUNT",
        help="a vehicle host's user, e.g. v01:16 for `arena vehicle --id v01 --count 16` "
        "(repeatable)",
    )
    p.add_argument(
        "--zenohd",
        metavar="ENDPOINT",
        default=None,
        help="also write zenohd.json5: the stock zenohd as this arena's router, listening here",
    )
    p.add_argument("--state-dir", metavar="DIR", default=None, help="default $ARENA_STATE_DIR, "
                   "else ~/.local/state/zenoh-arena")  # fmt: skip
    p.set_defaults(func=cmd_credentials)

    p = sub.add_parser(
        "compile",
        help="compile the model kernels once (a fresh clone, an image build)",
        description="Compile the numba kernels of the live processes into their cache, or load "
        "them if the cache is current; `arena up` does this itself before it starts anything.",
    )
    p.set_defaults(func=cmd_compile)
