"""The campaign's figures, drawn by processes of their own.

Importing matplotlib and laying out the figure's axes take as long as simulating the paper's
campaign, and drawing it as long again. The command therefore starts these processes as it
starts (:func:`prestart`), one per part of the figure's columns (PARTS, by default one; the
environment variable ARENA_FIGURE_PROCESSES sets it): while the simulator runs, each imports
matplotlib and, once told the number of cases, lays out its part's axes and tick marks
(:func:`arena.campaign.fig5.layout`). The command then sends the pictures
(:class:`arena.campaign.fig5.Picture`, plain arrays); each process draws its columns on a canvas
of the whole figure's size, the others hand their pixels to the first, which takes the darker of
each pixel (the parts draw on white and never overlap: the same pixels as one process drawing
everything) and saves the PNG.

The parent talks to a child through its stdin, in pickles: ``("layout", [ncase, ...])``, then
``("draw", [(path, picture), ...], parts_dir)``, and to the first child, once the others are
done, ``("merge",)``. A child exits 0 once its work is done, non-zero with its error on stderr;
at end of input without a draw request it exits 0 and writes nothing.

    python -m arena.campaign.figure_process PART PARTS
"""

from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from arena.campaign.fig5 import Picture

PARTS = int(os.environ.get("ARENA_FIGURE_PROCESSES", "1"))
"""Processes a figure is drawn by. One: on the 2-core machine the command measured best with
one, since a second one's matplotlib import takes CPU from the simulation; two or more pay on
more cores, or on a figure of many cases."""


class FigureError(RuntimeError):
    """A figure process failed; its message is the child's last line of error."""


def columns(ncase: int, part: int, parts: int) -> range:
    """The cases part ``part`` of ``parts`` draws."""
    return range(part * ncase // parts, (part + 1) * ncase // parts)


class _Child:
    """One process drawing part ``part`` of ``parts``."""

    def __init__(self, part: int, parts: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "arena.campaign.figure_process", str(part), str(parts)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=dict(os.environ, MPLBACKEND="agg"),
        )

    def send(self, message: tuple) -> bool:
        """False if the child no longer reads."""
        try:
            pickle.dump(message, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            return False
        return True

    def wait(self) -> None:
        _, err = self.proc.communicate()
        if self.proc.returncode != 0:
            lines = err.decode(errors="replace").strip().splitlines() or ["no message"]
            raise FigureError(f"the figure process failed: {lines[-1]}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(OSError, ValueError):
            self.proc.communicate()


class FigureProcess:
    """The parent's end of the processes drawing one run's figures."""

    def __init__(self, parts: int = PARTS) -> None:
        self.children = [_Child(i, parts) for i in range(parts)]
        self.parts_dir: str | None = None

    def _send(self, message: tuple, children=None) -> None:
        for ch in self.children if children is None else children:
            if not ch.send(message):
                self.finish()  # a child died: raise its error
                raise FigureError("a figure process stopped reading")

    def layout(self, ncases: list[int]) -> None:
        """Lay out one figure per entry of ``ncases`` (its number of cases) ahead of the data."""
        self._send(("layout", list(ncases)))

    def draw(self, jobs: list[tuple[Path, Picture]]) -> None:
        """Draw and save each picture to its path (atomically); :meth:`finish` waits for it."""
        if len(self.children) > 1:
            self.parts_dir = tempfile.mkdtemp(prefix="arena-fig5-")
        self._send(("draw", [(str(p), pic) for p, pic in jobs], self.parts_dir))

    def finish(self) -> None:
        """Wait until the figures are saved; FigureError if a process failed."""
        try:
            for ch in self.children[1:]:
                ch.wait()
            if len(self.children) > 1:
                self._send(("merge",), self.children[:1])
            self.children[0].wait()
        except BaseException:
            self.cancel()
            raise
        self._clean()

    def cancel(self) -> None:
        """Stop the processes, whatever they are doing."""
        for ch in self.children:
            ch.kill()
        self._clean()

    def _clean(self) -> None:
        if self.parts_dir is not None:
            shutil.rmtree(self.parts_dir, ignore_errors=True)
            self.parts_dir = None


_spare: FigureProcess | None = None


def prestart() -> None:
    """Start the figure processes now, for a later :func:`take`."""
    global _spare
    if _spare is None:
        _spare = FigureProcess()


def take() -> FigureProcess:
    """The processes :func:`prestart` started, or new ones."""
    global _spare
    fp, _spare = _spare, None
    return fp if fp is not None else FigureProcess()


def discard() -> None:
    """Stop prestarted processes nobody took (the command failed or drew nothing)."""
    global _spare
    fp, _spare = _spare, None
    if fp is not None:
        fp.cancel()


def main(part: int, parts: int) -> int:
    """A child: lay out, then draw its part; the first child merges the parts and saves."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C reaches the whole process group
    import matplotlib
    import numpy as np

    from arena.campaign import fig5

    matplotlib.use("agg")
    laid_out: list = []
    stdin = sys.stdin.buffer

    def message():
        try:
            return pickle.load(stdin)
        except EOFError:
            return None

    while (m := message()) is not None:
        if m[0] == "layout":
            laid_out = [fig5.layout(n, columns(n, part, parts)) for n in m[1]]
            continue
        _, jobs, parts_dir = m
        mine = []
        for k, (path, pic) in enumerate(jobs):
            n = len(pic.columns)
            ready = laid_out[k] if k < len(laid_out) and laid_out[k][1].shape[1] == n else None
            fig = fig5.draw(pic, ready, columns(n, part, parts))
            if parts == 1:
                fig5.save(fig, path)
            elif part > 0:
                tmp = Path(parts_dir) / f"{k}-{part}.tmp.npy"
                np.save(tmp, fig5.pixels(fig))
                os.replace(tmp, Path(parts_dir) / f"{k}-{part}.npy")
            else:
                mine.append(fig5.pixels(fig))
        if part > 0 or parts == 1:
            return 0
        if message() != ("merge",):
            return 0
        for k, (path, _) in enumerate(jobs):
            rgba = mine[k]
            for other in range(1, parts):
                np.minimum(rgba, np.load(Path(parts_dir) / f"{k}-{other}.npy"), out=rgba)
            fig5.save_pixels(rgba, path)
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), int(sys.argv[2])))
