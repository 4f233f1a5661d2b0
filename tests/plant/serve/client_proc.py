"""A client process for the watchdog tests: connect, arm, keep heartbeating, wait."""

from __future__ import annotations

import sys
import time

from plant.link.client import PlantClient


def main(address: str) -> None:
    with PlantClient.connect(address, timeout_s=2.0) as c:
        c.arm()
        c.set(torque_demand_nm=40.0)
        sys.stdout.write("armed\n")
        sys.stdout.flush()
        while True:  # heartbeats flow from the client's thread until stopped or killed
            time.sleep(0.1)


if __name__ == "__main__":
    main(sys.argv[1])
