"""The campaign's figures, drawn in a process of their own.

Importing matplotlib and laying out the figure's axes take as long as simulating the paper's
campaign. The command therefore starts this process as it starts (:func:`prestart`): while the
simulator runs, it imports matplotlib and, once told the number of cases, lays out the axes and
their tick marks (:func:`arena.campaign.fig5.layout`). The command then sends the pictures
(:class:`arena.campaign.fig5.Picture`, plain arrays) and waits for the files.

The parent talks to the child through its stdin, in pickles: ``("layout", [ncase, ...])``, then
``("draw", [(path, picture), ...])``. The child exits 0 once the files are saved, non-zero with its
error on stderr; at end of input without a draw request it exits 0 and writes nothing.

    python -m arena.campaign.figure_process
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path

from arena.campaign import fig5


class FigureError(RuntimeError):
    """The figure process failed; its message is the child's last line of error."""


class FigureProcess:
    """The parent's end of one figure process."""

    def __init__(self) -> None:
        env = dict(os.environ, MPLBACKEND="agg")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "arena.campaign.figure_process"],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=env,
        )

    def _send(self, message: tuple) -> None:
        try:
            pickle.dump(message, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
        except BrokenPipeError:
            self.finish()  # the child died: raise its error
            raise FigureError("the figure process stopped reading") from None

    def layout(self, ncases: list[int]) -> None:
        """Lay out one figure per entry of ``ncases`` (its number of cases) ahead of the data."""
        self._send(("layout", list(ncases)))

    def draw(self, jobs: list[tuple[Path, fig5.Picture]]) -> None:
        """Draw and save each picture to its path (atomically); :meth:`finish` waits for it."""
        self._send(("draw", [(str(p), pic) for p, pic in jobs]))

    def finish(self) -> None:
        """Wait until the child has saved its files; FigureError if it failed."""
        _, err = self.proc.communicate()
        if self.proc.returncode != 0:
            lines = err.decode(errors="replace").strip().splitlines() or ["no message"]
            raise FigureError(f"the figure process failed: {lines[-1]}")

    def cancel(self) -> None:
        """Stop the child, whatever it is doing."""
        if self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(OSError, ValueError):
            self.proc.communicate()


_spare: FigureProcess | None = None


def prestart() -> None:
    """Start a figure process now, for a later :func:`take`."""
    global _spare
    if _spare is None:
        _spare = FigureProcess()


def take() -> FigureProcess:
    """The process :func:`prestart` started, or a new one."""
    global _spare
    fp, _spare = _spare, None
    return fp if fp is not None else FigureProcess()


def discard() -> None:
    """Stop a prestarted process nobody took (the command failed or drew nothing)."""
    global _spare
    fp, _spare = _spare, None
    if fp is not None:
        fp.cancel()


def main() -> int:
    """The child: lay out, then draw and save, as the parent asks."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C reaches the whole process group
    import matplotlib

    matplotlib.use("agg")
    laid_out: list = []
    stdin = sys.stdin.buffer
    while True:
        try:
            kind, body = pickle.load(stdin)
        except EOFError:
            return 0
        if kind == "layout":
            laid_out = [fig5.layout(n) for n in body]
        elif kind == "draw":
            for k, (path, pic) in enumerate(body):
                ready = laid_out[k] if k < len(laid_out) else None
                if ready is not None and ready[1].shape[1] != len(pic.columns):
                    ready = None
                fig5.save(fig5.draw(pic, ready), path)
            return 0


if __name__ == "__main__":
    sys.exit(main())
