"""The sim's MAVLink vehicle endpoint: setpoint-to-motion latency and the GUIDED timeout.

An in-process vehicle (real-time clock) on loopback UDP, a pymavlink ground station:
take off to 5 m, then from a hover send 2 m/s forward (BODY_OFFSET_NED, 1479) at
20 Hz and time until the vehicle reports 0.2 m/s and 1.0 m/s (vehicle clock, from
the first setpoint's send), then stop sending and time until the speed falls
below 1.5 m/s (GUID_TIMEOUT is 3 s). Prints JSON; ``--repeats`` runs it N times.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import statistics
import time
from typing import Any

from pymavlink import mavutil

from sim_server.env import ChaseEnv
from sim_server.mavlink_vehicle import (
    MavlinkVehicle,
    VehicleConfig,
    lone_env_holder,
    vehicle_env_config,
)

m: Any = mavutil.mavlink


def newest(conn: Any, kind: str) -> Any:
    while conn.recv_msg() is not None:
        pass
    return conn.messages.get(kind)


def until(conn: Any, test: Any, timeout_s: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = test()
        if value:
            return value
        conn.select(0.005)
    raise RuntimeError("timed out")


def one_run(seed: int) -> dict[str, float]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    env = ChaseEnv(vehicle_env_config(seed=seed))
    config = VehicleConfig(url=f"udpout:127.0.0.1:{port}")
    with MavlinkVehicle(lone_env_holder(env), config):
        until(conn, lambda: newest(conn, "HEARTBEAT"))
        conn.mav.command_long_send(1, 1, 511, 0, 32, 10_000, 0, 0, 0, 0, 0)  # as fast as it goes
        conn.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        conn.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 5)
        until(conn, lambda: (p := newest(conn, "LOCAL_POSITION_NED")) and p.z < -4.8)
        time.sleep(1.0)
        start_ms = newest(conn, "LOCAL_POSITION_NED").time_boot_ms
        wall0 = time.monotonic()
        marks: dict[str, float] = {}
        while "move_1.0_s" not in marks:
            conn.mav.set_position_target_local_ned_send(
                0, 1, 1, 9, 1479, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0
            )
            p = newest(conn, "LOCAL_POSITION_NED")
            v = math.hypot(p.vx, p.vy)
            for name, threshold in (("move_0.2_s", 0.2), ("move_1.0_s", 1.0)):
                if v >= threshold and name not in marks:
                    marks[name] = (p.time_boot_ms - start_ms) / 1000.0
                    marks[name.replace("_s", "_wall_s")] = time.monotonic() - wall0
            time.sleep(0.05)
        for _ in range(20):  # cruise 1 s
            conn.mav.set_position_target_local_ned_send(
                0, 1, 1, 9, 1479, 0, 0, 0, 2, 0, 0, 0, 0, 0, 0, 0
            )
            time.sleep(0.05)
        last_ms = newest(conn, "LOCAL_POSITION_NED").time_boot_ms

        def slow() -> Any:
            q = newest(conn, "LOCAL_POSITION_NED")
            return q if math.hypot(q.vx, q.vy) < 1.5 else None

        stopped = until(conn, slow)
        marks["timeout_stop_s"] = (stopped.time_boot_ms - last_ms) / 1000.0
    env.close()
    conn.close()
    return marks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    runs = [one_run(seed) for seed in range(args.repeats)]
    summary = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(json.dumps({"runs": runs, "median": summary, "vehicle_dt_s": 0.05}, indent=2))


if __name__ == "__main__":
    main()
