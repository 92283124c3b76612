"""The simulated vehicle's MAVLink 2 UDP endpoint: links, peers, framing, send and receive.

Links are laid out like PX4 SITL (``mavlink start -u 18570 -o 14550`` for the GCS and
``-u 14580 -o 14540`` for the onboard/API side): each link listens on its bind port, sends to its
default remote, and also answers every peer that talks to it (peers are learned from incoming
datagrams and forgotten when silent).  Each peer gets its own parser, so interleaved datagrams
of two peers never corrupt each other's frames.

:class:`MavlinkEndpoint` is a mixin of :class:`~services.vehicle.sim_vehicle.SimVehicle`: it
owns ``_links`` and the ``rx_*``/``tx_*`` counters of ``stats`` and hands every parsed message
to ``_handle`` (:class:`~services.vehicle.commands.CommandHandler`).

Signing (``signing_key`` of :class:`~services.vehicle.sim_vehicle.SimVehicle`): every message
sent is signed (link id = the link's index), and, as ArduPilot with signing on, every message
received unsigned or wrongly signed is dropped before it is handled, counted in
``stats["rx_unsigned"]`` / ``stats["rx_bad_signature"]`` and logged (the first ten, then every
hundredth).  One replay window is shared by all peers, so a signed message captured from the
onboard's socket and replayed from another is refused too.
"""

from __future__ import annotations

import logging
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from common.errors import MavlinkError
from services.protocols.mavlink_signing import (
    SignedMAVLink,
    enable_signing,
    is_signature_reject,
    refresh_timestamp,
)
from services.protocols.px4 import MessageWriter
from services.vehicle.params import MavlinkLinkParams, VehicleParams

log = logging.getLogger(__name__)


@dataclass
class Peer:
    addr: tuple[str, int]
    last_seen: float
    parser: SignedMAVLink
    #: ``parser.bad_signatures`` already counted (tells wrongly signed from unsigned rejects).
    bad_seen: int = 0


@dataclass
class Link:
    params: MavlinkLinkParams
    sock: socket.socket
    encoder: mavlink2.MAVLink
    writer: MessageWriter
    default_remote: tuple[str, int] | None
    peers: dict[tuple[str, int], Peer] = field(default_factory=dict)

    def targets(self) -> list[tuple[str, int]]:
        out = list(self.peers)
        if self.default_remote is not None and self.default_remote not in self.peers:
            out.append(self.default_remote)
        return out



class MavlinkEndpoint:
    """Mixin: the UDP links of a simulated vehicle (see the module docstring)."""

    params: VehicleParams
    stats: dict[str, int]
    _links: list[Link]
    _signing_key: bytes | None
    _sign_streams: dict[tuple[int, int, int], int]

    if TYPE_CHECKING:  # provided by the other mixins of SimVehicle

        def _handle(self, lk: Link, msg: mavlink2.MAVLink_message, t: float) -> None:
            ...

    @property
    def mavlink_addresses(self) -> list[tuple[str, int]]:
        """Bound (host, port) of each open link, in ``params.mavlink.links`` order."""
        out = []
        for lk in self._links:
            host, port = lk.sock.getsockname()[:2]
            out.append((str(host), int(port)))
        return out

    def _open_link(self, lp: MavlinkLinkParams) -> Link:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # No SO_REUSEADDR: on Linux it lets two vehicles share a UDP port silently.
            sock.bind((lp.bind_host, lp.bind_port))
        except OSError as exc:
            sock.close()
            raise MavlinkError(
                f"MAVLink link {lp.name!r}: cannot bind UDP {lp.bind_host}:{lp.bind_port}: {exc}"
            ) from exc
        sock.setblocking(False)
        writer = MessageWriter()
        mp = self.params.mavlink
        enc = SignedMAVLink(writer, srcSystem=mp.system_id, srcComponent=mp.component_id)
        if self._signing_key is not None:
            enable_signing(enc, self._signing_key, link_id=len(self._links))
        remote = (lp.remote_host, lp.remote_port) if lp.remote_port > 0 else None
        log.info(
            "MAVLink link %s: listening on %s, sending to %s%s",
            lp.name,
            sock.getsockname()[:2],
            remote,
            ", signed" if self._signing_key is not None else "",
        )
        return Link(lp, sock, enc, writer, remote)

    def _send(self, link: Link, msg: mavlink2.MAVLink_message) -> None:
        refresh_timestamp(link.encoder)
        link.encoder.send(msg)
        data = link.writer.buf
        for addr in link.targets():
            try:
                link.sock.sendto(data, addr)
                self.stats["tx_messages"] += 1
            except OSError as exc:
                # A full buffer or an unreachable peer must not stop the simulation.
                self.stats["tx_errors"] += 1
                log.debug("MAVLink send to %s failed: %s", addr, exc)

    def _broadcast(self, build: Callable[[mavlink2.MAVLink], mavlink2.MAVLink_message]) -> None:
        for lk in self._links:
            self._send(lk, build(lk.encoder))

    def _drain(self, t: float) -> None:
        mp = self.params.mavlink
        now = time.monotonic()
        for lk in self._links:
            for _ in range(mp.max_packets_per_step):
                try:
                    data, addr = lk.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    # ICMP errors from earlier sends surface here on some systems.
                    self.stats["rx_bad"] += 1
                    log.debug("MAVLink recv on %s: %s", lk.params.name, exc)
                    continue
                self.stats["rx_datagrams"] += 1
                peer = self._peer(lk, (str(addr[0]), int(addr[1])), now)
                try:
                    msgs = peer.parser.parse_buffer(data) or []
                except Exception as exc:  # pymavlink raises assorted errors on garbage
                    self.stats["rx_bad"] += 1
                    log.debug("MAVLink garbage from %s: %s", addr, exc)
                    continue
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        if is_signature_reject(msg):
                            self._signature_reject(peer, addr)
                        else:
                            self.stats["rx_bad"] += 1
                        continue
                    self.stats["rx_messages"] += 1
                    try:
                        self._handle(lk, msg, t)
                    except (ValueError, TypeError, OverflowError, struct.error) as exc:
                        self.stats["rx_rejected"] += 1
                        n = self.stats["rx_rejected"]
                        # Every rejection is counted; a flood is not logged line by line.
                        if n <= 10 or n % 100 == 0:
                            log.warning(
                                "MAVLink %s from %s rejected (%d so far): %s",
                                msg.get_type(),
                                addr,
                                n,
                                exc,
                            )
                    except Exception:
                        # A message we mishandle must not take the vehicle down mid-flight.
                        self.stats["rx_rejected"] += 1
                        log.exception("MAVLink %s from %s: handler failed", msg.get_type(), addr)
            stale = [a for a, p in lk.peers.items() if now - p.last_seen > mp.peer_timeout_s]
            for a in stale:
                del lk.peers[a]

    def _signature_reject(self, peer: Peer, addr: tuple[str, int]) -> None:
        if peer.parser.bad_signatures > peer.bad_seen:
            peer.bad_seen = peer.parser.bad_signatures
            key, what = "rx_bad_signature", "wrongly signed (other key or replayed)"
        else:
            key, what = "rx_unsigned", "unsigned"
        self.stats[key] += 1
        n = self.stats["rx_unsigned"] + self.stats["rx_bad_signature"]
        if n <= 10 or n % 100 == 0:
            log.warning("MAVLink signing: %s message from %s:%d ignored (%d unsigned, "
                        "%d wrongly signed so far)", what, addr[0], addr[1],
                        self.stats["rx_unsigned"], self.stats["rx_bad_signature"])

    def _peer(self, lk: Link, addr: tuple[str, int], now: float) -> Peer:
        peer = lk.peers.get(addr)
        if peer is None:
            if len(lk.peers) >= self.params.mavlink.max_peers_per_link:
                oldest = min(lk.peers.values(), key=lambda p: p.last_seen)
                del lk.peers[oldest.addr]
            parser = SignedMAVLink(None)
            if self._signing_key is not None:
                enable_signing(parser, self._signing_key, sign_outgoing=False,
                               stream_timestamps=self._sign_streams)
            parser.robust_parsing = True
            peer = Peer(addr, now, parser)
            lk.peers[addr] = peer
            log.info("MAVLink link %s: new peer %s:%d", lk.params.name, *addr)
        peer.last_seen = now
        return peer
