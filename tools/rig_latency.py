#!/usr/bin/env python3
"""The rig emulator node, recording when each command arrives into its control period.

A plant command for the train front door (--plant-cmd): it runs cartpole_rig_node unchanged
and, at exit, writes every command's arrival time into its period (plant seconds after the
tick that published the state it answers, i.e. the graph's state -> action round trip plus the
tick's own work) to --log as JSON.  rig_emulator.lockstep's command latency is this figure.

    ros_ws/install/snn_mh_launch/lib/snn_mh_launch/train --env CartPole-v1 --seed 0 --episodes 20 \\
        --out runs/latency --record 0 --sampler-param test_episodes:=0 \\
        --plant-cmd ".venv/bin/python tools/rig_latency.py --log runs/latency/arrivals.json"
"""

from __future__ import annotations

import atexit
import json
import sys
from pathlib import Path

import numpy as np

import rig_emulator.cartpole_rig as cartpole_rig


def main(argv: list[str]) -> None:
    if "--log" not in argv:
        raise SystemExit("rig_latency.py needs --log PATH")
    at = argv.index("--log")
    log = Path(argv[at + 1])
    ros_args = [sys.argv[0], *argv[:at], *argv[at + 2 :]]
    arrivals: list[float] = []
    command = cartpole_rig.CartPoleRig.command

    def recording(self, rig, action, arrival_s):
        arrivals.append(float(arrival_s))
        return command(self, rig, action, arrival_s)

    def write():
        later = np.array([a for a in arrivals if a > 0.0])  # a releasing command arrives at 0
        quantiles = (
            {f"p{q}": float(np.percentile(later, q)) for q in (50, 90, 99)} if later.size else {}
        )
        log.write_text(json.dumps({"commands": len(arrivals), **quantiles, "arrivals": arrivals}))

    cartpole_rig.CartPoleRig.command = recording
    atexit.register(write)
    from rig_emulator.rig_node import main as rig_main

    rig_main(ros_args)


if __name__ == "__main__":
    main(sys.argv[1:])
