"""Where each vehicle powers on: its pad, which is also the home its missions fly about."""

from __future__ import annotations

from channels.identity import id_number

PADS_PER_LAYER = 16


def spawn_position(vid: str) -> tuple[float, float]:
    """A 4 x 4 grid of 2 m pitch, then the same grid offset by 1 m (32 pads inside the 10 x 10 m
    arena); v01 on the first pad."""
    j = (id_number(vid) - 1) % (2 * PADS_PER_LAYER)
    layer, j = divmod(j, PADS_PER_LAYER)
    x = -3.0 + 2.0 * (j % 4) + layer
    y = -3.0 + 2.0 * (j // 4) + layer
    return x, y
