"""Where the live fleet's CPU goes: per process, per thread, and per Python function.

Starts the fleet as `arena up` packs it (router, mocap, ground station, vehicle processes of
``--per-process`` vehicles, 0: arena up's auto packing) on loopback, waits until every vehicle is
in offboard flight, then over ``--seconds``:

* each process's CPU (utime + stime from /proc, % of one core) split by thread name (Zenoh's
  runtime threads, the Python main thread, the interpreter's others), from /proc/<pid>/task;
* with ``--spy``, ``py-spy record --nonblocking`` on each process's Python threads: the share
  of samples per leaf function and per category (Zenoh's Python API, msgspec, numba kernels,
  the fleet's own Python, waiting), so the Python side can be read next to the Rust threads.

py-spy samples without stopping the processes (``--nonblocking``), at ``--rate`` Hz, at the
default priority (the fleet's SCHED_FIFO threads preempt it, so it takes fewer samples than asked,
more of them where the fleet sleeps); it costs some CPU of its own, so the late-step and latency
figures of a profiled run are not the fleet's (bench/bench_fleet.py measures those). Needs py-spy
(pip install py-spy) and root or ptrace permission.

    .venv/bin/python bench/profile_fleet.py --vehicles 64 --spy
    .venv/bin/python bench/profile_fleet.py --vehicles 128 --seconds 20
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from arena.launcher import auto_per_process  # noqa: E402
from tests.live_helpers import LiveArena  # noqa: E402

HZ = os.sysconf("SC_CLK_TCK")


CATEGORIES = (  # (category, substrings of a frame "function (file)"), first match wins
    ("waiting", ("sleep", "wait (", "select", "try_recv", "recv (", "_wait_for_tstate_lock")),
    ("zenoh put/get", ("put (zenoh", "zenoh/", "session.py", "liveliness")),
    ("msgspec", ("msgspec",)),
    ("numba kernels", ("numba", "vehicle/", "arena/stages.py", "arena/offboard.py",
                       "arena/estimator.py", "mocap/model.py")),
    ("numpy", ("numpy",)),
)  # fmt: skip


def _threads(pid: int) -> dict[str, float]:
    """CPU seconds so far of each thread name of ``pid`` (threads of one name summed)."""
    out: dict[str, float] = collections.defaultdict(float)
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                raw = f.read()
        except OSError:
            continue
        name = raw[raw.index("(") + 1 : raw.rindex(")")]
        rest = raw.rsplit(")", 1)[1].split()
        cpu = (float(rest[11]) + float(rest[12])) / HZ
        key = "python main" if tid == str(pid) else _thread_kind(name)
        out[key] += cpu
    return out


def _thread_kind(name: str) -> str:
    """Zenoh's runtime threads are named after their pool (rx-0, tx-0, net-0, acc-0, app-0)."""
    base = name.rstrip("0123456789").rstrip("-_")
    return f"zenoh {base}" if base in ("rx", "tx", "net", "acc", "app") else name


def _category(frame: str) -> str:
    for cat, needles in CATEGORIES:
        if any(n in frame for n in needles):
            return cat
    return "fleet Python"


def _collapsed(path: Path) -> tuple[collections.Counter, collections.Counter, int]:
    """Leaf-function and category sample counts of a py-spy raw (collapsed) file."""
    leaves: collections.Counter = collections.Counter()
    cats: collections.Counter = collections.Counter()
    total = 0
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return leaves, cats, 0
    for line in lines:
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        count = int(n)
        frames = stack.split(";")
        leaf = frames[-1]
        total += count
        leaves[leaf] += count
        # the category of the deepest frame that has one, so a kernel called from the loop counts
        # as the kernel, and a sleep inside zenoh as waiting
        cat = "fleet Python"
        for fr in reversed(frames):
            c = _category(fr)
            if c != "fleet Python":
                cat = c
                break
        cats[cat] += count
    return leaves, cats, total


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=64)
    ap.add_argument("--per-process", type=int, default=0, help="0: arena up's auto packing")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--rate", type=int, default=200, help="py-spy samples per second")
    ap.add_argument("--top", type=int, default=8, help="leaf functions shown per process")
    ap.add_argument("--mission", default="circle", choices=("hover", "circle", "line"))
    ap.add_argument("--spy", action="store_true", help="also sample the Python threads (py-spy)")
    a = ap.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if a.spy and not Path(spy).exists():
        print("profile_fleet: py-spy is not installed (pip install py-spy)", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # the fleet goes too (finally)
    k = a.per_process or auto_per_process(a.vehicles)
    tmp = Path(tempfile.mkdtemp(prefix="profile-fleet-"))
    arena = LiveArena(tmp)
    try:
        ids = arena.start_fleet(a.vehicles, a.mission, per_process=k, truth=False, batched=True)
        try:
            arena.wait(lambda: arena.all_flying(ids, 0.5), 90.0, "fleet flying")
            flying = "every vehicle in offboard flight"
        except AssertionError:  # beyond the machine: profile it as it is
            arena.pump()
            n = sum(1 for v in ids if (t := arena.tel.get(v)) is not None and t.phase == "offboard")
            flying = f"NOT flying: {n} of {len(ids)} in offboard after 90 s"
        time.sleep(3.0)  # past the take-off transients
        procs = {name: p.pid for name, p in arena.procs.items()}
        spies = {
            name: subprocess.Popen(
                [
                    spy,
                    "record",
                    "--nonblocking",
                    "-r",
                    str(a.rate),
                    "-d",
                    str(int(a.seconds)),
                    "--format",
                    "raw",
                    "-o",
                    str(tmp / f"{name}.txt"),
                    "-p",
                    str(pid),
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )  # fmt: skip
            for name, pid in procs.items()
            if a.spy
        }
        before = {name: _threads(pid) for name, pid in procs.items()}
        t0 = time.monotonic()
        load0 = os.getloadavg()[0]
        if not spies:
            time.sleep(a.seconds)
        for s in spies.values():
            try:
                s.wait(timeout=a.seconds + 30)
            except subprocess.TimeoutExpired:
                s.kill()
        dt = time.monotonic() - t0
        after = {name: _threads(pid) for name, pid in procs.items()}
        arena.pump()
        late = [t.late_steps / max(t.steps, 1) for v in ids if (t := arena.tel.get(v)) is not None]
        _report(a, k, dt, load0, flying, late, procs, before, after, tmp)
    finally:
        arena.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


def _report(a, k, dt, load0, flying, late, procs, before, after, tmp) -> None:
    print(
        f"{a.vehicles} vehicles ({-(-a.vehicles // k)} processes x {k}), mission {a.mission}, "
        f"{dt:.0f} s profiled, {os.cpu_count()} cores, load {load0:.2f}; {flying}; late steps "
        f"since start (incl. take-off) max {100 * max(late, default=0):.2f} %; "
        + (f"py-spy at {a.rate} Hz (where the Python threads were when it ran)" if a.spy else "")
    )
    groups: dict[str, list[str]] = collections.defaultdict(list)
    for name in procs:
        groups["vehicle processes" if name.startswith("v") else name].append(name)
    print(f"\n{'process':<20} {'CPU %':>7}  threads (% of one core)")
    total = 0.0
    for group, names in groups.items():
        threads: dict[str, float] = collections.defaultdict(float)
        for name in names:
            for th, cpu in after[name].items():
                threads[th] += cpu - before[name].get(th, 0.0)
        cpu = 100.0 * sum(threads.values()) / dt
        total += cpu
        top = sorted(threads.items(), key=lambda kv: -kv[1])[:6]
        parts = ", ".join(f"{th} {100.0 * c / dt:.1f}" for th, c in top if c > 0)
        label = f"{group} ({len(names)})" if len(names) > 1 else group
        print(f"{label:<20} {cpu:>7.1f}  {parts}")
    print(f"{'all':<20} {total:>7.1f}  (of {100 * (os.cpu_count() or 1)})", flush=True)
    for group, names in groups.items():
        leaves: collections.Counter = collections.Counter()
        cats: collections.Counter = collections.Counter()
        n = 0
        for name in names:
            lv, ct, tot = _collapsed(tmp / f"{name}.txt")
            leaves.update(lv)
            cats.update(ct)
            n += tot
        if not n:
            continue
        print(f"\n{group}: {n} Python samples; by category: " + ", ".join(
            f"{c} {100.0 * m / n:.0f} %" for c, m in cats.most_common()
        ))  # fmt: skip
        for leaf, m in leaves.most_common(a.top):
            print(f"  {100.0 * m / n:5.1f} %  {leaf[:110]}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
