"""The vehicle's end of a MAVLink link: sockets in, pymavlink's codec for the bytes.

The sim plays the autopilot, so it needs the autopilot's side of the usual link
strings: ``udpout:HOST:PORT`` (send to a ground station listening there, as
ArduPilot SITL does to 14550), ``udpin:HOST:PORT`` (listen; reply to whoever
spoke) and ``tcpin:HOST:PORT`` (listen for ground stations, as SITL does on 5760).
pymavlink's ``mavtcpin`` takes one client and never notices it leave, so the
sockets are handled here and pymavlink only packs and parses: each TCP client
gets its own parser (a byte stream), every peer gets every message we send.
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_server.mavlink_telemetry import MavMessage

SCHEMES = ("udpout", "udpin", "tcpin")
MAX_PEERS = 8
"""TCP clients (or UDP senders, for ``udpin``) served at once."""
UDP_PEER_TTL_S = 30.0
"""A ``udpin`` peer not heard from for this long is no longer sent to."""
READ_BYTES = 65536


class LinkError(Exception):
    """A link string that cannot be opened (bad scheme, host or port)."""


@dataclass(frozen=True)
class LinkAddress:
    scheme: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> LinkAddress:
        """``udpout:127.0.0.1:14550`` → (``udpout``, ``127.0.0.1``, 14550)."""
        parts = url.split(":")
        if len(parts) != 3 or parts[0] not in SCHEMES:
            raise LinkError(
                f"link {url!r}: expected one of {', '.join(s + ':HOST:PORT' for s in SCHEMES)}"
            )
        try:
            port = int(parts[2])
        except ValueError as exc:
            raise LinkError(f"link {url!r}: port {parts[2]!r} is not a number") from exc
        if not 0 <= port <= 65535 or (port == 0 and parts[0] == "udpout"):
            raise LinkError(f"link {url!r}: port out of range")
        return cls(parts[0], parts[1], port)


def _parser() -> Any:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True  # bad bytes become bad_data messages, never exceptions
    return parser


@dataclass
class _TcpClient:
    sock: socket.socket
    parser: Any = field(default_factory=_parser)


class VehicleLink:
    """Send every message to every peer; receive parsed messages from any of them."""

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        self.address = LinkAddress.parse(url)
        self.url = url
        self._packer = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._udp_parser = _parser()
        self._udp_peers: dict[tuple[str, int], float] = {}
        self._tcp_clients: list[_TcpClient] = []
        self._listen: socket.socket | None = None
        self._udp: socket.socket | None = None
        a = self.address
        try:
            if a.scheme == "tcpin":
                self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._listen.bind((a.host, a.port))
                self._listen.listen(MAX_PEERS)
                self._listen.setblocking(False)
            else:
                self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._udp.setblocking(False)
                if a.scheme == "udpin":
                    self._udp.bind((a.host, a.port))
                else:
                    host = socket.gethostbyname(a.host)
                    self._udp_peers[(host, a.port)] = float("inf")  # fixed: never expires
            sock = self._listen or self._udp
            assert sock is not None
            # Kept, not asked for later: a vehicle that failed has closed its socket, and
            # its status (which names this port) must still answer.
            self._bound_port = int(sock.getsockname()[1])
        except OSError as exc:
            self.close()
            raise LinkError(f"link {url!r}: {exc}") from exc

    @property
    def bound_port(self) -> int:
        """The local port (useful after asking for port 0)."""
        return self._bound_port

    @property
    def bound_url(self) -> str:
        """The link string with the real local port (for ``udpout`` the peer's)."""
        a = self.address
        port = a.port if a.scheme == "udpout" else self.bound_port
        return f"{a.scheme}:{a.host}:{port}"

    @property
    def peers(self) -> int:
        return len(self._tcp_clients) if self._listen is not None else len(self._udp_peers)

    def send(self, msg: MavMessage) -> None:
        """Pack once (one sequence number) and send to every peer; lost peers are dropped."""
        data = msg.pack(self._packer)
        self._packer.seq = (self._packer.seq + 1) % 256
        if self._udp is not None:
            now = time.monotonic()
            for peer, seen in list(self._udp_peers.items()):
                if now - seen > UDP_PEER_TTL_S:
                    del self._udp_peers[peer]
                    continue
                with contextlib.suppress(OSError):  # nobody listening yet: keep sending
                    self._udp.sendto(data, peer)
        for client in list(self._tcp_clients):
            try:
                client.sock.sendall(data)
            except OSError:
                self._drop(client)

    def receive(self, timeout_s: float) -> list[MavMessage]:
        """Messages that arrive within ``timeout_s`` (returns at the first batch)."""
        sockets: list[socket.socket] = [c.sock for c in self._tcp_clients]
        for s in (self._listen, self._udp):
            if s is not None:
                sockets.append(s)
        try:
            readable, _, _ = select.select(sockets, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            return []
        messages: list[MavMessage] = []
        for sock in readable:
            if sock is self._listen:
                self._accept()
            elif sock is self._udp:
                messages += self._read_udp()
            else:
                client = next(c for c in self._tcp_clients if c.sock is sock)
                messages += self._read_tcp(client)
        return [m for m in messages if m.get_type() != "BAD_DATA"]

    def _accept(self) -> None:
        assert self._listen is not None
        try:
            sock, _ = self._listen.accept()
        except OSError:
            return
        if len(self._tcp_clients) >= MAX_PEERS:
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._tcp_clients.append(_TcpClient(sock))

    def _read_udp(self) -> list[MavMessage]:
        assert self._udp is not None
        out: list[MavMessage] = []
        for _ in range(64):  # bounded: a flood cannot starve the physics
            try:
                data, peer = self._udp.recvfrom(READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            if self.address.scheme == "udpin" and (
                peer in self._udp_peers or len(self._udp_peers) < MAX_PEERS
            ):
                self._udp_peers[peer] = time.monotonic()
            out += self._udp_parser.parse_buffer(data) or []
        return out

    def _read_tcp(self, client: _TcpClient) -> list[MavMessage]:
        try:
            data = client.sock.recv(READ_BYTES)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:  # the client hung up
            self._drop(client)
            return []
        return client.parser.parse_buffer(data) or []

    def _drop(self, client: _TcpClient) -> None:
        if client in self._tcp_clients:
            self._tcp_clients.remove(client)
        client.sock.close()

    def close(self) -> None:
        for client in list(self._tcp_clients):
            self._drop(client)
        for s in (self._listen, self._udp):
            if s is not None:
                s.close()
