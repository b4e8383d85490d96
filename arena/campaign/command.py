"""`arena campaign run FILE --out DIR [--backend sim|zenoh] [--connect EP] [--seed N] [--ideal-too]
[--quiet]`

Writes DIR/trials.csv, DIR/summary.json, DIR/comparison.md and DIR/fig5.png, as one set: into a
temporary directory beside DIR, swapped into place at the end (arena.atomic.atomic_set), so an
interrupted run leaves DIR's previous complete set and its other files as they were. Prints the
comparison table on stdout and a progress bar on stderr (on a terminal, unless --quiet). A bad
file or argument exits 2 with one line naming it.

``--backend sim`` (default) flies the campaign as one lockstep-simulator batch; ``--backend zenoh``
flies the same file on live vehicle processes over Zenoh in real time (arena.campaign.live): a
private router on a free loopback port, or the router at ``--connect EP``. The live run writes the
same files with the same columns; it fails with exit status 1 and one line if the fleet cannot fly.
"""

from __future__ import annotations

import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import msgspec

from arena.atomic import atomic_set, atomic_write
from channels.args import UsageError, add_access_options

OUTPUTS = ("trials.csv", "summary.json", "comparison.md", "fig5.png")


def register(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="fault-injection campaigns (the paper's Fig. 5 first)",
        description="Fault-injection campaigns described by TOML files (see campaigns/).",
    )
    csub = p.add_subparsers(dest="campaign_command", required=True, metavar="{run}")
    r = csub.add_parser(
        "run",
        help="run a campaign file and write its results",
        description="Run every trial of every case of FILE as one simulator batch (or, with "
        "--backend zenoh, on live vehicle processes over Zenoh) and write "
        + ", ".join(f"DIR/{o}" for o in OUTPUTS)
        + ".",
    )
    r.add_argument(
        "file", metavar="FILE", help="campaign TOML file, e.g. campaigns/paper_fig5.toml"
    )
    r.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    r.add_argument(
        "--backend",
        default="sim",
        metavar="{sim,zenoh}",
        help="where to fly: sim = the lockstep simulator (default), zenoh = live vehicle "
        "processes over Zenoh, in real time",
    )
    r.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="with --backend zenoh: use the router at ENDPOINT (e.g. tcp/127.0.0.1:7447) instead "
        "of spawning a private one; the campaign flies its own vehicles in its own arena name",
    )
    r.add_argument("--seed", type=int, metavar="N", help="override the file's seed")
    r.add_argument(
        "--ideal-too",
        action="store_true",
        help="also fly every trial on the paper's ideal vehicle (as ideal_too = true)",
    )
    r.add_argument(
        "--record",
        action="store_true",
        help="also write DIR/trials.mcap, openable in Foxglove: every trial's truth, onboard "
        "estimate, pose (200 Hz) and phase changes (simulator); the campaign's arena as "
        "`arena record` records it, each trial's vehicle and flight marked (--backend zenoh)",
    )
    r.add_argument(
        "--chunk",
        type=int,
        metavar="N",
        help="simulator: fly N trials at a time (default 1000): a larger campaign is flown in "
        "chunks and reduced to its rows as it goes, so memory holds one chunk's recordings",
    )
    r.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="simulator: processes flying the chunks (default: one per core when there is more "
        "than one chunk); the results do not depend on it",
    )
    r.add_argument("--quiet", action="store_true", help="no progress, no table")
    add_access_options(r)
    r.set_defaults(func=run_command)


class ProgressBar:
    """A one-line stderr bar, redrawn at most 20 times a second."""

    def __init__(self, label: str, total_s: float, stream=None, width: int = 30):
        self.label, self.total, self.width = label, total_s, width
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.last = -1.0

    def __call__(self, frac: float) -> None:
        now = time.perf_counter()
        if frac < 1.0 and now - self.last < 0.05:
            return
        self.last = now
        n = int(round(self.width * frac))
        self.stream.write(
            f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * frac:3.0f}%  "
            f"{frac * self.total:4.1f}/{self.total:g} s simulated, {now - self.t0:4.1f} s"
        )
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


def _options(args, c):
    """The campaign as the command line amends it (``--seed``, ``--ideal-too``), its output
    directory, and whether the ideal twins fly too."""
    if args.seed is not None:
        if not 0 <= args.seed <= 2**63 - 1:
            raise UsageError(f"--seed {args.seed}: must be in [0, 2**63 - 1]")
        c = msgspec.structs.replace(c, seed=args.seed)
    out = _out_dir(args.out)
    ideal_too = bool(args.ideal_too or c.ideal_too)
    if ideal_too and not c.ideal_too:
        c = msgspec.structs.replace(c, ideal_too=True)
    return c, out, ideal_too


def _out_dir(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {path}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {path}: cannot create: {exc.strerror or exc}") from None
    return out


BACKENDS = ("sim", "zenoh")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|ws|unixsock-stream)/\S+$")


def _connect(args) -> list[str] | None:
    """--backend / --connect, checked before anything runs (one-line UsageError)."""
    if args.backend not in BACKENDS:
        raise UsageError(f"--backend {args.backend!r}: must be one of {', '.join(BACKENDS)}")
    if args.connect is None:
        return None
    if args.backend != "zenoh":
        raise UsageError("--connect needs --backend zenoh")
    eps = [e.strip() for e in args.connect.split(",")]
    for e in eps:
        if not _ENDPOINT.match(e):
            raise UsageError(f"--connect {e!r}: not a Zenoh endpoint (e.g. tcp/127.0.0.1:7447)")
    return eps


def _count(args, name: str, lo: int, hi: int) -> int | None:
    value = getattr(args, name, None)
    if value is not None and not lo <= value <= hi:
        raise UsageError(f"--{name} {value}: must be in [{lo}, {hi}]")
    return value


def run_command(args) -> int:
    from arena.campaign import figure_process

    t_start = time.perf_counter()
    try:
        connect = _connect(args)
        if args.backend == "zenoh":
            figure_process.discard()  # the live run draws its figures once it has flown
            from arena.campaign import spec

            return _run_live(args, spec.load(args.file), connect, t_start)
        return _run_sim(args, figure_process.take(), t_start)
    finally:
        figure_process.discard()


def _run_sim(args, figures, t_start: float) -> int:
    """--backend sim: one batch, or chunks of --chunk trials for a larger campaign."""
    from arena.campaign import metrics, runner, spec, streaming

    try:
        chunk = _count(args, "chunk", 1, 100_000_000) or streaming.CHUNK
        jobs = _count(args, "jobs", 1, 256)
        c = spec.load(args.file)
        c, out, ideal_too = _options(args, c)
        record = bool(getattr(args, "record", False))
        n = runner.count(c, ideal_too)
        figures.layout([len(c.case)] * len(c.profiles_of()))
        if n > chunk and not record:  # --record keeps every trial's recording: one batch
            return _run_chunked(args, c, ideal_too, out, chunk, jobs, figures, t_start)

        bar = None
        if not args.quiet and sys.stderr.isatty():
            bar = ProgressBar(f"{c.name}: {n} trials", c.duration)
        try:
            result = runner.run(c, ideal_too, bar, record=record)
        finally:
            if bar is not None:
                bar.close()

        t_metrics = time.perf_counter()
        rows = metrics.trial_rows(result)
        summary = metrics.summarize(result, rows, source=str(args.file))
        table, t_fig, t_end = _write_outputs(out, result, rows, summary, figures)
    except BaseException:
        figures.cancel()
        raise

    if not args.quiet:
        print(table, end="")
        print(
            f"{c.name}: {len(result.trials)} trials; simulation {result.sim_seconds:.2f} s, "
            f"metrics {t_fig - t_metrics:.2f} s, figure {t_end - t_fig:.2f} s, "
            f"total {t_end - t_start:.2f} s -> {out}/{{{','.join(OUTPUTS)}}}",
            file=sys.stderr,
        )
    return 0


def _run_chunked(args, c, ideal_too, out, chunk, jobs, figures, t_start: float) -> int:
    """A campaign of more than ``chunk`` trials (arena.campaign.streaming): trials.csv is written
    as the chunks are flown, into the new set's directory."""
    import os

    from arena.campaign import compare, fig5, metrics, runner, streaming

    n_chunks = len(streaming.spans(runner.count(c, ideal_too), chunk))
    jobs = jobs if jobs is not None else min(os.cpu_count() or 1, n_chunks)
    line = None if args.quiet else streaming.ProgressLine(c.name)
    names = (*OUTPUTS[:-1], *fig5.file_names(c.profiles_of()))
    with atomic_set(out, names) as new:
        try:
            s = streaming.run(
                c, ideal_too, new / "trials.csv", chunk, jobs, line, source=str(args.file)
            )
        finally:
            if line is not None:
                line.close()
        t_fig = time.perf_counter()
        table = compare.markdown(s.summary)
        metrics.write_summary_json(new / "summary.json", s.summary)
        with atomic_write(new / "comparison.md") as f:
            f.write(table)
        figures.draw([(new / name, pic) for name, pic in s.pictures])
        figures.finish()
        t_end = time.perf_counter()
    if not args.quiet:
        print(table, end="")
        print(
            f"{c.name}: {s.trials} trials in {s.chunks} chunks of at most {chunk} on {jobs} "
            f"process{'es' if jobs > 1 else ''}; flying and metrics {t_fig - t_start:.1f} s "
            f"({s.trials / max(t_fig - t_start, 1e-9):.0f} trials/s), figure "
            f"{t_end - t_fig:.2f} s, total {t_end - t_start:.1f} s -> "
            f"{out}/{{{','.join(OUTPUTS)}}}",
            file=sys.stderr,
        )
    return 0


def _write_outputs(
    out, result, rows: list[dict], summary: dict, figures=None
) -> tuple[str, float, float]:
    """trials.csv, summary.json, comparison.md and fig5.png, the same for either backend, as one
    set: written into a temporary directory beside ``out`` and swapped into place at the end
    (arena.atomic.atomic_set: only these four files are replaced, the directory's other files
    stay); returns the comparison table and when the figure started and ended. The figures are
    drawn by ``figures`` (arena.campaign.figure_process; default: a new one)."""
    from arena.campaign import compare, fig5, figure_process, metrics

    if figures is None:
        figures = figure_process.take()
    table = compare.markdown(summary)
    live_log = getattr(result, "flight_log", None)
    recorded = getattr(result, "flight", None) is not None or live_log is not None
    names = (*OUTPUTS[:-1], *fig5.names(result), *(("trials.mcap",) if recorded else ()))
    try:
        with atomic_set(out, names) as new:
            t_fig = time.perf_counter()
            figures.draw([(new / name, pic) for name, pic in fig5.pictures(result, rows)])
            if recorded:
                from arena.campaign import recording

                if live_log is not None:
                    where = recording.write_live(new / "trials.mcap", result)
                else:
                    where = recording.write(new / "trials.mcap", result)
                for row, t in zip(rows, result.trials, strict=True):
                    row["recording"] = where[t.index]
            metrics.write_trials_csv(new / "trials.csv", rows)
            metrics.write_summary_json(new / "summary.json", summary)
            with atomic_write(new / "comparison.md") as f:
                f.write(table)
            figures.finish()
            t_end = time.perf_counter()
    except BaseException:
        figures.cancel()
        raise
    return table, t_fig, t_end


def _run_live(args, c, connect, t_start: float) -> int:
    from arena.campaign import live

    c, out, ideal_too = _options(args, c)
    live.check_campaign(c)  # refuse what cannot fly live before starting anything

    bar = None
    if not args.quiet and sys.stderr.isatty():
        n = sum(c.trials_of(k) for k in c.case) * (2 if ideal_too else 1)
        bar = ProgressBar(f"{c.name} (live): {n} trials", c.duration)
    tmp = (
        Path(tempfile.mkdtemp(prefix="arena-campaign-")) if getattr(args, "record", False) else None
    )
    try:
        result = live.run(
            c,
            ideal_too,
            connect,
            bar,
            state_dir=args.state_dir,
            insecure=args.insecure,
            record=None if tmp is None else tmp / "arena.mcap",
        )
        if bar is not None:
            bar.close()
            bar = None
        return _live_outputs(args, c, result, out, t_start)
    except live.LiveError as exc:
        print(f"arena campaign: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _live_outputs(args, c, result, out, t_start: float) -> int:
    from arena.campaign import metrics

    t_metrics = time.perf_counter()
    rows = result.rows
    summary = metrics.summarize(result, rows, source=str(args.file))
    summary["backend"] = "zenoh"
    summary["nets"] = True  # the live arena always has its nets (live.check_campaign notes it)
    summary["live"] = result.info
    table, t_fig, t_end = _write_outputs(out, result, rows, summary)
    if not args.quiet:
        print(table, end="")
        print(
            f"{c.name}: {len(result.trials)} trials live over Zenoh; flying "
            f"{result.sim_seconds:.1f} s, metrics {t_fig - t_metrics:.2f} s, figure "
            f"{t_end - t_fig:.2f} s, total {t_end - t_start:.1f} s -> "
            f"{out}/{{{','.join(OUTPUTS)}}}",
            file=sys.stderr,
        )
    return 0
