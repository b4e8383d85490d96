"""What a vehicle accepts: the physical bounds of a command and of a state update.

The firmware refuses any value outside them (:func:`vehicle.firmware.receive_command`,
``receive_update``), and the message schema of :mod:`channels.messages` declares the same ranges,
so a value is judged by one set of numbers wherever it is checked.
"""

from __future__ import annotations

import math

MAX_THRUST = 100.0  # m/s^2, mass-normalised collective thrust c
MAX_RATE = 50.0  # rad/s, commanded body rate
MAX_SPEED = 50.0  # m/s
MAX_ANGLE = math.pi  # rad
MAX_POSITION = 1000.0  # m
