"""The vehicle process of one live flight: each vehicle flies its own trial's error model.

`arena vehicle` draws each vehicle's errors from its id; a campaign's vehicles instead fly the
very gyro bias and thrust factors the simulator draws for their trials' seeds, and the campaign's
[firmware]. The campaign writes them to a JSON file and starts
``python -m arena.campaign.live.vehicles FILE``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import msgspec
import numpy as np

from arena.campaign.live.plan import Flight, firmware_params, trial_vehicle
from arena.campaign.spec import Campaign
from vehicle import firmware
from vehicle.config import Vehicle, to_builtins
from vehicle.errormodel import ErrorDraw


def write_spec(
    path: Path, c: Campaign, flight: Flight, connect: list[str], arena: str, insecure: bool
) -> Path:
    """The flight's vehicles, for :func:`main`: ids, endpoints, firmware and each one's draw."""
    spec = {
        "ids": [lane.vid for lane in flight.lanes],
        "connect": connect,
        "arena": arena,
        "insecure": insecure,
        # per vehicle: each lane's trial flies its own case's [firmware] and profile
        "firmware_params": _per_vehicle([firmware_params(c, lane.trial) for lane in flight.lanes]),
        "draws": [
            {
                "model": to_builtins(trial_vehicle(c, lane.trial)),
                "gyro_bias": list(lane.trial.gyro_bias),
                "gamma": list(lane.trial.gamma),
                "accel_bias": list(lane.trial.accel_bias),
            }
            for lane in flight.lanes
        ],
    }
    path.write_text(json.dumps(spec))
    return path


def _per_vehicle(params: list[dict]) -> dict[str, list]:
    """One list per FIRMWARE_PARAMS field, a value per hosted vehicle (vehicle.firmware.new)."""
    names = sorted({k for p in params for k in p})
    defaults = firmware.FIRMWARE_PARAMS.fields
    return {k: [p.get(k, defaults[k].default) for p in params] for k in names}


def argv(path: Path) -> list[str]:
    return [sys.executable, "-m", "arena.campaign.live.vehicles", str(path)]


def main(path: str) -> int:
    from arena import vehicle_process
    from channels import credentials

    a = json.loads(Path(path).read_text())
    cred = None if a["insecure"] else credentials.load().for_role("campaign", a["arena"])
    draws = [
        ErrorDraw(
            msgspec.convert(d["model"], Vehicle),
            np.array(d["gyro_bias"]),
            np.array(d["gamma"]),
            np.array(d["accel_bias"]),
        )
        for d in a["draws"]
    ]
    return vehicle_process.run(
        a["ids"],
        a["connect"],
        a["arena"],
        firmware_params=a["firmware_params"],
        draws=draws,
        credential=cred,
        remember=False,  # a campaign's vehicle starts each flight with what the trial gives it
    )


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
