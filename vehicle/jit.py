"""The one compiler setting for every model kernel.

``error_model="numpy"`` gives IEEE semantics (x / 0 -> inf, not an exception) so a bad value can
never raise inside the 800 Hz loop; inputs are validated where they enter instead. ``cache=True``
keeps the compiled kernels on disk beside the sources.
"""

import functools

import numba as nb

jit = functools.partial(nb.njit, cache=True, error_model="numpy")
