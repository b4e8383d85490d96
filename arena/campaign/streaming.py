"""A campaign too large for one batch: flown in chunks of trials, each reduced to its trials.csv
rows as soon as it is flown, so memory holds one chunk's recordings at a time, whatever the
number of trials.

Every trial's result depends on its seed alone (arena.campaign.runner), so the chunks can be flown
in any order, by several processes at once (``jobs``), and still give the rows of one batch, byte
for byte. The parent writes the rows in the batch order as the chunks come back
(metrics.TrialsWriter) and keeps only what the summary and the figure need: the numeric columns
(metrics.Tally) and the paths of the first FIGURE_TRIALS model trials of each case. The figure's
typical trial (the median of its case) is known only at the end: it is flown again, alone.
"""

from __future__ import annotations

import math
import multiprocessing
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arena.atomic import atomic_write
from arena.campaign import fig5, metrics, runner
from arena.campaign.spec import Campaign
from arena.sim import Rec

CHUNK = 1000  # trials flown at once: ~60 MB of 100 Hz recordings for 8 s trials
FIGURE_TRIALS = 50  # model trials per case and profile whose paths fig5 draws


@dataclass
class Chunk:
    """What the parent keeps of a flown chunk of trials ``start`` to ``stop``."""

    start: int
    stop: int
    case_index: list[int]  # per row
    rows: list[dict]
    paths: dict[int, np.ndarray]  # trial index -> (n, 3) x, y, phase at 50 Hz (drawn trials)
    onsets: dict[int, tuple[float, float]]  # trial index -> x, y at onset (drawn trials)
    sim_seconds: float
    vehicle_steps: int


@dataclass
class Streamed:
    """A campaign flown in chunks: its summary, figures and what it cost."""

    summary: dict
    pictures: list[tuple[str, fig5.Picture]]
    trials: int
    chunks: int
    sim_seconds: float  # kernel time summed over the chunks (and processes)
    vehicle_steps: int
    largest_chunk: int
    wall_seconds: float = 0.0
    extra: dict = field(default_factory=dict)


def spans(total: int, chunk: int) -> list[tuple[int, int]]:
    """The chunks of ``total`` trials, ``chunk`` at most each, in batch order."""
    return [(a, min(a + chunk, total)) for a in range(0, total, chunk)]


def drawn(c: Campaign, ideal_too: bool) -> set[int]:
    """The trials whose paths fig5 draws: the first FIGURE_TRIALS model trials of each case and
    profile."""
    out: set[int] = set()
    first = 0
    for _, variant, _, n in runner.blocks(c, ideal_too):
        if variant == "model":
            out.update(range(first, first + min(n, FIGURE_TRIALS)))
        first += n
    return out


def fly(c: Campaign, ideal_too: bool, start: int, stop: int, draw: set[int]) -> Chunk:
    """Fly trials ``start`` to ``stop`` as one batch and reduce them to rows."""
    trials = runner.trials_of(c, ideal_too, start, stop)
    b, _ = runner.build(c, trials=trials)
    t0 = time.perf_counter()
    rec = runner.simulate(b, c.duration)
    sim_seconds = time.perf_counter() - t0
    r = runner.Result(c, trials, b, rec, runner.REC_EVERY, sim_seconds)
    rows = metrics.trial_rows(r)
    paths, onsets = {}, {}
    for j, t in enumerate(trials):
        if t.index in draw:
            d = rec[j][~np.isnan(rec[j][:, 0])].astype(float)
            paths[t.index] = d[::2][:, [Rec.x, Rec.y, Rec.phase]]
            if not math.isnan(float(b.sim["t_onset"][j])):
                onsets[t.index] = tuple(float(x) for x in b.sim["onset_pos"][j][:2])
    return Chunk(
        start, stop, [t.case_index for t in trials], rows, paths, onsets, sim_seconds,
        int(b.sim["k"].sum()),
    )  # fmt: skip


def _fly(task: tuple) -> Chunk:
    return fly(*task)


def _worker() -> None:
    """A chunk process: Ctrl-C is the parent's to handle; one thread, as the processes share
    the cores."""
    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    numba.set_num_threads(1)


def _flown(tasks: list[tuple], jobs: int) -> Iterator[Chunk]:
    """The chunks flown, in order: here, or by ``jobs`` processes."""
    if jobs <= 1:
        for task in tasks:
            yield _fly(task)
        return
    pool = multiprocessing.get_context("spawn").Pool(jobs, initializer=_worker)
    try:
        yield from pool.imap(_fly, tasks)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def run(
    c: Campaign,
    ideal_too: bool,
    trials_csv: Path,
    chunk: int = CHUNK,
    jobs: int = 1,
    progress: Callable[[int, int], None] | None = None,
    source: str = "",
) -> Streamed:
    """Fly ``c`` in chunks of ``chunk`` trials on ``jobs`` processes, writing trials.csv to
    ``trials_csv`` (atomically, complete at the end) as the chunks come; ``progress(done,
    total)`` after each."""
    t0 = time.perf_counter()
    total = runner.count(c, ideal_too)
    profiles = c.profiles_of()
    names = metrics.AIDED_NAMES if profiles != ["paper"] else metrics.NAMES
    draw = drawn(c, ideal_too)
    tasks = [(c, ideal_too, a, b, {i for i in draw if a <= i < b}) for a, b in spans(total, chunk)]
    tally = metrics.Tally()
    paths: dict[int, np.ndarray] = {}
    onsets: dict[int, tuple[float, float]] = {}
    sim_seconds, steps, largest = 0.0, 0, 0
    with atomic_write(trials_csv, newline="") as f:
        writer = metrics.TrialsWriter(f, names)
        for ch in _flown(tasks, jobs):
            writer.write(ch.rows)
            for ci, row in zip(ch.case_index, ch.rows, strict=True):
                tally.add(ci, row)
            paths.update(ch.paths)
            onsets.update(ch.onsets)
            sim_seconds += ch.sim_seconds
            steps += ch.vehicle_steps
            largest = max(largest, ch.stop - ch.start)
            if progress is not None:
                progress(ch.stop, total)
    summary = metrics.summary_of(c, profiles, ideal_too, tally, source)
    pics = _pictures(c, ideal_too, tally, paths, onsets)
    return Streamed(
        summary, pics, total, len(tasks), sim_seconds, steps, largest,
        time.perf_counter() - t0,
    )  # fmt: skip


def _pictures(
    c: Campaign,
    ideal_too: bool,
    tally: metrics.Tally,
    paths: dict[int, np.ndarray],
    onsets: dict[int, tuple[float, float]],
) -> list[tuple[str, fig5.Picture]]:
    """fig5's pictures from the kept paths and each case's typical trial, flown again."""
    first = 0
    model_blocks = []  # (profile, case index, first trial index, trials)
    for profile, variant, ci, n in runner.blocks(c, ideal_too):
        if variant == "model":
            model_blocks.append((profile, ci, first, n))
        first += n
    typical = [a + tally.typical(ci, p) for p, ci, a, _ in model_blocks]
    again = [runner.trials_of(c, ideal_too, i, i + 1)[0] for i in typical]
    b, _ = runner.build(c, trials=again)
    rec = runner.simulate(b, c.duration)
    r = runner.Result(c, again, b, rec, runner.REC_EVERY, 0.0)
    rows = metrics.trial_rows(r)
    profiles = c.profiles_of()
    out = []
    for name, profile in zip(fig5.file_names(profiles), profiles, strict=True):
        columns = []
        for j, (p, ci, a, n) in enumerate(model_blocks):
            if p != profile:
                continue
            case = c.case[ci]
            shown = [i for i in range(a, a + n) if i in paths]
            base = fig5.picture_column(
                r, rows, j, f"{case.name}\n{n} trials, v0 = {case.initial_speed:g} m/s"
            )
            if len(shown) < n:
                base.title = (
                    f"{case.name}\n{n} trials ({len(shown)} drawn), v0 = {case.initial_speed:g} m/s"
                )
            base.paths = [paths[i] for i in shown]
            pts = [onsets[i] for i in shown if i in onsets]
            base.onsets = np.asarray(pts, dtype=float).reshape(-1, 2)
            columns.append(base)
        out.append((name, fig5.Picture(fig5.title_of(c.name, profile, profiles), columns)))
    return out


class ProgressLine:
    """``name: 12000/100000 trials (12 %), 35 s, ETA 4:10`` on stderr: redrawn in place on a
    terminal, one line per update (at most one a second) otherwise."""

    def __init__(self, label: str, stream=None) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = -math.inf

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < 1.0:
            return
        self.last = now
        elapsed = now - self.t0
        eta = elapsed / done * (total - done) if done else math.nan
        text = (
            f"{self.label}: {done}/{total} trials ({100 * done / total:.0f} %), "
            f"{_clock(elapsed)} elapsed, ETA {_clock(eta)}"
        )
        self.stream.write(f"\r{text}  " if self.tty else text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _clock(s: float) -> str:
    if math.isnan(s):
        return "?"
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"
