"""Plain pymavlink ground-station helpers for the MAVLink tests (no project code inside).

The vehicle is judged by what arrives on the wire: these helpers drain the link
(``recv_match`` alone would hand back stale messages) and wait, bounded in wall
time, for a condition on the newest message of a type.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink import mavutil

WAIT_S = 10.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Ground:
    """A ground station on one pymavlink connection, talking to system 1 component 1."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.acks: list[Any] = []
        self.seen: list[Any] = []

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def drain(self) -> None:
        for _ in range(5000):
            msg = self.conn.recv_msg()
            if msg is None:
                return
            if msg.get_type() == "COMMAND_ACK":
                self.acks.append(msg)
            self.seen.append(msg)
            del self.seen[:-2000]

    def latest(self, kind: str) -> Any:
        return self.conn.messages.get(kind)

    def until(self, test: Callable[[], Any], timeout_s: float = WAIT_S) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.drain()
            value = test()
            if value:
                return value
            self.conn.select(0.02)
        raise AssertionError(f"condition not met within {timeout_s} s")

    def heartbeat(self, timeout_s: float = WAIT_S) -> Any:
        return self.until(lambda: self.latest("HEARTBEAT"), timeout_s)

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int:
        """COMMAND_LONG to 1/1 and the result of its ACK."""
        self.drain()
        self.acks.clear()
        p = [*params, *[0.0] * (7 - len(params))]
        self.mav.command_long_send(1, 1, command, 0, *p)
        ack = self.until(
            lambda: next((a for a in self.acks if a.command == command), None), timeout_s
        )
        return int(ack.result)

    def position(self) -> Any:
        """A LOCAL_POSITION_NED newer than now."""
        self.drain()
        before = self.latest("LOCAL_POSITION_NED")
        stamp = before.time_boot_ms if before is not None else -1
        return self.until(
            lambda: (
                (m := self.latest("LOCAL_POSITION_NED")) is not None
                and m.time_boot_ms > stamp
                and m
            )
        )

    def velocity(
        self, vx: float, vy: float, vz: float, rate: float = 0.0, frame: int = 9, mask: int = 1479
    ) -> None:
        self.mav.set_position_target_local_ned_send(
            0, 1, 1, frame, mask, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, rate
        )

    def stream(self, seconds_sim: float, send: Callable[[], None], hz: float = 20.0) -> Any:
        """Call ``send`` at ``hz`` (wall) until the vehicle clock advanced ``seconds_sim``."""
        start = self.position().time_boot_ms
        deadline = time.monotonic() + WAIT_S + seconds_sim
        while time.monotonic() < deadline:
            send()
            self.drain()
            m = self.latest("LOCAL_POSITION_NED")
            if m.time_boot_ms - start >= seconds_sim * 1000:
                return m
            time.sleep(1.0 / hz)
        raise AssertionError("vehicle clock did not advance")

    def close(self) -> None:
        self.conn.close()
