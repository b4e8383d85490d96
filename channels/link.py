"""A link model as plain data: delay, jitter, loss and outage of one channel of one vehicle.

The lockstep simulator applies it to its in-flight queues; the Zenoh transport applies the same
record to real messages, so a fault can degrade a real link.
"""

from __future__ import annotations

from vehicle.jit import jit
from vehicle.records import Field, RecordSpec
from vehicle.rng import uniform

LINK = RecordSpec(
    "link",
    [
        Field("delay", 0.0, doc="fixed one-way delay, s"),
        Field("jitter", 0.0, doc="extra delay, uniform in [0, jitter], s"),
        Field("loss", 0.0, doc="probability that a message is dropped"),
        Field("down", False, "?", doc="outage: every message is dropped"),
        Field("rng", 1, "u8"),
        Field("rng_has_spare", False, "?"),
        Field("rng_spare", 0.0),
        Field("sent", 0, "i8"),
        Field("dropped", 0, "i8"),
    ],
)


@jit
def transit(link) -> float:
    """Delay for one message in seconds, or -1 if the link drops it."""
    link.sent += 1
    if link.down or (link.loss > 0.0 and uniform(link) <= link.loss):
        link.dropped += 1
        return -1.0
    d = link.delay
    if link.jitter > 0.0:
        d += link.jitter * uniform(link)
    return d
