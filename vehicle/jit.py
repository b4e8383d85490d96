"""The one compiler setting for every model kernel, and where the compiled kernels are kept.

``error_model="numpy"`` gives IEEE semantics (x / 0 -> inf, not an exception) so a bad value can
never raise inside the 800 Hz loop; inputs are validated where they enter instead.

``cache=True`` keeps the compiled kernels on disk. Numba invalidates a cached kernel only when *its
own* source file changes, not when a function it calls from another file, or a module constant it
froze, does: after an edit (or a ``git pull``) to vehicle/estimator.py, arena/sim.py's cached
kernel would go on running the old estimator. So the cache lives in a directory keyed by a digest
of every model source (:func:`source_digest`), under the system temp dir: unchanged sources reuse
it, any edit starts a fresh one (a cold compile costs ~15 s of CPU; a directory holds ~3 MB).
``NUMBA_CACHE_DIR``, when set (the Docker image sets it and compiles at build time), wins.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pathlib
import tempfile

_ROOT = pathlib.Path(__file__).resolve().parents[1]
_PACKAGES = ("vehicle", "arena", "mocap", "channels")
# modules whose constants the kernels freeze at compile time without defining a kernel themselves
_CONSTANTS = (
    "vehicle/jit.py",
    "vehicle/hummingbird.py",
    "vehicle/phases.py",
    "vehicle/records.py",
    "vehicle/limits.py",
    "channels/faults.py",  # the order of its SIM_KINDS numbers the simulator's fault kinds
)


def source_digest(root: pathlib.Path = _ROOT) -> str:
    """Digest of every source that can end up inside a compiled kernel: the files that define
    kernels (they decorate with ``@jit``) and the constant modules above. Process, transport and
    dashboard code does not count, so editing it does not force a recompile."""
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for p in sorted((root / pkg).glob("*.py")):
            text = p.read_bytes()
            if b"@jit" in text or f"{pkg}/{p.name}" in _CONSTANTS:
                h.update(p.name.encode())
                h.update(text)
    return h.hexdigest()[:16]


def cache_dir() -> str:
    """The kernel cache of these sources for this user."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return os.path.join(tempfile.gettempdir(), f"zenoh-arena-numba-{uid}-{source_digest()}")


if not os.environ.get("NUMBA_CACHE_DIR"):
    os.environ["NUMBA_CACHE_DIR"] = cache_dir()

import numba as nb  # noqa: E402

nb.core.config.reload_config()  # numba may have been imported (and read its config) before us

jit = functools.partial(nb.njit, cache=True, error_model="numpy")
