"""Link fault injection between the companion and the autopilot: in lockstep and over UDP.

:class:`FaultSpec` says what happens to each chunk (a UDP datagram, or one frame in lockstep) in one
direction: dropped, duplicated, held back and delivered after the next one (reordered), one byte
flipped (corrupted), delayed (fixed + uniform jitter), or swallowed during a link cut. One
:class:`FaultInjector` per direction applies it with an injected ``numpy.random.Generator``, so a
run is reproducible from its seed.

- Lockstep: :class:`LockstepFaults` provides ``uplink_filter`` / ``downlink_filter`` / ``on_step``
  for :class:`harness.lockstep.LockstepRun` (delayed chunks are delivered from ``on_step``).
- Real time: :class:`UdpFaultProxy` sits between ``sitl`` and ``companion fly`` on loopback::

      sitl --offboard-port P --offboard-local-port L     (the SITL sends to the proxy at P)
      python -m harness.faultproxy --listen P --sitl L --companion C --drop 0.05 ...
      companion fly --connect udpin://127.0.0.1:C

  It also reads the autopilot's HEARTBEATs passing through, so a cut can be armed at a phase:
  ``--cut-after-offboard 3.5:1.0`` cuts both directions for 1 s, 3.5 s after OFFBOARD was entered.

Nothing here forges MAVLink: a signed link stays signed; corrupted or replayed (duplicated,
reordered) frames are what the receivers' CRC and signing checks must reject.
"""

from __future__ import annotations

import argparse
import asyncio
import heapq
import itertools
import json
import logging
import math
import signal
import socket
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["FaultSpec", "FaultInjector", "FaultCounters", "LockstepFaults", "UdpFaultProxy", "main"]

log = logging.getLogger(__name__)

_REORDER_HOLD_S = 0.05   # a held-back chunk is released after this long if nothing follows it


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults of one direction. Probabilities are per chunk, in [0, 1]; times in seconds.

    ``cuts``: ``(start_s, duration_s)`` windows (on the injector's clock) in which every chunk is
    lost. ``delay_s + U(0, jitter_s)`` is a queueing delay: chunks keep their order (only
    ``reorder`` reorders).
    """

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    cuts: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"FaultSpec.{name}: expected a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"FaultSpec.{name}: expected 0..60 s, got {v!r}")
        for c in self.cuts:
            if len(c) != 2 or not (math.isfinite(c[0]) and math.isfinite(c[1]) and c[1] >= 0):
                raise ValueError(f"FaultSpec.cuts: expected (start_s, duration_s >= 0) pairs, got {c!r}")

    @property
    def active(self) -> bool:
        return bool(self.drop or self.duplicate or self.reorder or self.corrupt or self.delay_s
                    or self.jitter_s or self.cuts)


@dataclass(slots=True)
class FaultCounters:
    chunks_in: int = 0
    delivered: int = 0
    dropped: int = 0
    cut: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delayed: int = 0


class FaultInjector:
    """Applies a :class:`FaultSpec` to a stream of chunks; returns ``(deliver_at_s, bytes)`` events."""

    def __init__(self, spec: FaultSpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self.rng = rng
        self.cuts: list[tuple[float, float]] = [(float(a), float(a) + float(d)) for a, d in spec.cuts]
        self.counters = FaultCounters()
        self._held: tuple[float, bytes] | None = None
        self._last_at = -math.inf

    def cut(self, start_s: float, duration_s: float) -> None:
        """Add a cut window (e.g. armed when the landing reaches some phase)."""
        self.cuts.append((float(start_s), float(start_s) + float(duration_s)))

    def in_cut(self, t_s: float) -> bool:
        return any(a <= t_s < b for a, b in self.cuts)

    def push(self, data: bytes, t_s: float) -> list[tuple[float, bytes]]:
        """One chunk arriving at ``t_s``; returns what to deliver and when (maybe nothing, maybe 3)."""
        sp, rng, c = self.spec, self.rng, self.counters
        c.chunks_in += 1
        out: list[tuple[float, bytes]] = []
        if self.in_cut(t_s):
            c.cut += 1
            return self.release_held(t_s, force=True) if self._held else out
        if sp.drop and rng.random() < sp.drop:
            c.dropped += 1
            return out
        if sp.corrupt and rng.random() < sp.corrupt and data:
            b = bytearray(data)
            i = int(rng.integers(len(b)))
            b[i] ^= int(rng.integers(1, 256))
            data = bytes(b)
            c.corrupted += 1
        at = t_s
        if sp.delay_s or sp.jitter_s:
            # queueing delay: jitter never reorders (a FIFO link); reordering is its own fault
            at = t_s + sp.delay_s + (float(rng.random()) * sp.jitter_s if sp.jitter_s else 0.0)
            at = max(at, self._last_at)
            self._last_at = at
            c.delayed += 1
        copies = 2 if (sp.duplicate and rng.random() < sp.duplicate) else 1
        if copies == 2:
            c.duplicated += 1
        if self._held is None and sp.reorder and rng.random() < sp.reorder:
            self._held = (at, data)      # goes out after the next chunk
            c.reordered += 1
            if copies == 2:
                out.append((at, data))
            c.delivered += len(out)
            return out
        for _ in range(copies):
            out.append((at, data))
        if self._held is not None:
            h_at, h_data = self._held
            self._held = None
            out.append((max(at, h_at), h_data))
        c.delivered += len(out)
        return out

    def release_held(self, t_s: float, force: bool = False) -> list[tuple[float, bytes]]:
        """The held-back chunk, if it has waited long enough (or ``force``)."""
        if self._held is None:
            return []
        at, data = self._held
        if force or t_s - at >= _REORDER_HOLD_S:
            self._held = None
            if self.in_cut(t_s):
                self.counters.cut += 1
                return []
            self.counters.delivered += 1
            return [(max(at, t_s), data)]
        return []


class LockstepFaults:
    """Hooks for :class:`harness.lockstep.LockstepRun`: pass ``uplink_filter=f.uplink``,
    ``downlink_filter=f.downlink``, ``on_step=f.on_step``.

    ``then`` (optional) is called from ``on_step`` as well, e.g. to arm a cut at a landing phase
    through :attr:`up` / :attr:`down` (:meth:`FaultInjector.cut`).
    """

    def __init__(self, uplink: FaultSpec = FaultSpec(), downlink: FaultSpec = FaultSpec(), *,
                 rng: np.random.Generator, then: Callable[[Any], None] | None = None) -> None:
        self.up = FaultInjector(uplink, rng)
        self.down = FaultInjector(downlink, rng)
        self.then = then
        self._q: list[tuple[float, int, int, bytes]] = []   # (t, seq, direction 0 up / 1 down, data)
        self._seq = itertools.count()
        self._run: Any = None

    def _filter(self, inj: FaultInjector, direction: int, data: bytes, t: float) -> bytes | None:
        now: list[bytes] = []
        for at, d in inj.push(bytes(data), t):
            if at <= t:
                now.append(d)
            else:
                heapq.heappush(self._q, (at, next(self._seq), direction, d))
        return b"".join(now) or None

    def uplink(self, data: bytes, t: float) -> bytes | None:
        return self._filter(self.up, 0, data, t)

    def downlink(self, data: bytes, t: float) -> bytes | None:
        return self._filter(self.down, 1, data, t)

    def cut(self, start_s: float, duration_s: float) -> None:
        """Cut both directions."""
        self.up.cut(start_s, duration_s)
        self.down.cut(start_s, duration_s)

    def on_step(self, run: Any) -> None:
        t = run.sim_ns * 1e-9
        for inj, direction in ((self.up, 0), (self.down, 1)):
            for at, d in inj.release_held(t):
                heapq.heappush(self._q, (at, next(self._seq), direction, d))
        q = self._q
        while q and q[0][0] <= t:
            _, _, direction, d = heapq.heappop(q)
            if direction == 0:
                run.sim.write(d)
            else:
                run.transport.feed(d)
        if self.then is not None:
            self.then(run)

    @property
    def pending(self) -> int:
        return len(self._q)


# ---------------------------------------------------------------------- UDP proxy
class _Side(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpFaultProxy, side: str) -> None:
        self.proxy, self.side = proxy, side

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.proxy._on_datagram(self.side, data, addr)

    def error_received(self, exc: Exception) -> None:
        self.proxy.errors += 1


class UdpFaultProxy:
    """A UDP man-in-the-middle on loopback applying a :class:`FaultSpec` per direction.

    Parameters
    ----------
    listen_port : int
        Where the SITL sends its frames (its ``--offboard-port``).
    sitl_port : int
        The SITL's local port (``--offboard-local-port``): companion frames go there.
    companion_port : int
        The companion's ``udpin`` port: SITL frames go there.
    uplink, downlink : FaultSpec
        Companion -> SITL and SITL -> companion; cut windows are on the proxy's clock (s since
        :meth:`start`).
    """

    def __init__(self, listen_port: int, sitl_port: int, companion_port: int, *,
                 uplink: FaultSpec = FaultSpec(), downlink: FaultSpec = FaultSpec(),
                 rng: np.random.Generator, host: str = "127.0.0.1") -> None:
        self.host = host
        self.listen_port, self.sitl_port, self.companion_port = listen_port, sitl_port, companion_port
        self.up = FaultInjector(uplink, rng)
        self.down = FaultInjector(downlink, rng)
        self.errors = 0
        self._t0 = 0.0
        self._sitl_side: Any = None
        self._comp_side: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.offboard_since_s: float | None = None   # proxy time OFFBOARD was first seen
        self.phase_cuts: list[tuple[float, float]] = []   # (after OFFBOARD s, duration) to arm
        self.on_offboard: Callable[[float], None] | None = None
        self._hb_codec: Any = None

    def now_s(self) -> float:
        assert self._loop is not None
        return self._loop.time() - self._t0

    async def start(self) -> None:
        from mavcommon.codec import MavlinkCodec

        self._hb_codec = MavlinkCodec(255, 190)   # reads headers only; signatures are not checked here
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._t0 = loop.time()
        s1 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s1.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s1.bind((self.host, self.listen_port))
        s1.setblocking(False)
        s2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s2.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s2.bind((self.host, 0))
        s2.setblocking(False)
        _, self._sitl_side = await loop.create_datagram_endpoint(lambda: _Side(self, "sitl"), sock=s1)
        _, self._comp_side = await loop.create_datagram_endpoint(lambda: _Side(self, "companion"), sock=s2)

    def close(self) -> None:
        for p in (self._sitl_side, self._comp_side):
            if p is not None and getattr(p, "transport", None) is not None:
                p.transport.close()

    def cut(self, start_s: float, duration_s: float) -> None:
        self.up.cut(start_s, duration_s)
        self.down.cut(start_s, duration_s)

    def _on_datagram(self, side: str, data: bytes, addr) -> None:
        t = self.now_s()
        if side == "sitl":
            self._watch_mode(data, t)
            inj, proto, dest = self.down, self._comp_side, (self.host, self.companion_port)
        else:
            inj, proto, dest = self.up, self._sitl_side, (self.host, self.sitl_port)
        events = inj.release_held(t) + inj.push(data, t)
        for at, d in events:
            self._send_at(proto, d, dest, at)

    def _send_at(self, proto, data: bytes, dest, at_s: float) -> None:
        assert self._loop is not None
        delay = at_s - self.now_s()
        if delay <= 0:
            self._send(proto, data, dest)
        else:
            self._loop.call_later(delay, self._send, proto, data, dest)

    def _send(self, proto, data: bytes, dest) -> None:
        tr = getattr(proto, "transport", None)
        if tr is not None and not tr.is_closing():
            try:
                tr.sendto(data, dest)
            except OSError:
                self.errors += 1

    def _watch_mode(self, data: bytes, t: float) -> None:
        if self.offboard_since_s is not None or self._hb_codec is None:
            return
        try:
            msgs = self._hb_codec.decode(data, end_of_packet=True)
        except Exception:  # the proxy must never die on garbage
            return
        for m in msgs:
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF == 6:
                self.offboard_since_s = t
                for after, dur in self.phase_cuts:
                    self.cut(t + after, dur)
                if self.on_offboard is not None:
                    self.on_offboard(t)
                return

    def stats(self) -> dict[str, Any]:
        return {"uplink": asdict(self.up.counters), "downlink": asdict(self.down.counters),
                "errors": self.errors, "offboard_since_s": self.offboard_since_s,
                "cuts": self.up.cuts}


def _spec(args: argparse.Namespace, prefix: str) -> FaultSpec:
    def g(name: str) -> float:
        v = getattr(args, f"{prefix}_{name}")
        return getattr(args, name) if v is None else v
    return FaultSpec(drop=g("drop"), duplicate=g("duplicate"), reorder=g("reorder"),
                     corrupt=g("corrupt"), delay_s=g("delay_ms") / 1e3, jitter_s=g("jitter_ms") / 1e3)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m harness.faultproxy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", type=int, required=True, help="UDP port the SITL sends to")
    ap.add_argument("--sitl", type=int, required=True, help="the SITL's local UDP port")
    ap.add_argument("--companion", type=int, required=True, help="the companion's udpin port")
    ap.add_argument("--seed", type=int, default=0)
    for name, hlp in (("drop", "probability a datagram is lost"), ("duplicate", "... sent twice"),
                      ("reorder", "... held back behind the next one"), ("corrupt", "... gets one byte flipped")):
        ap.add_argument(f"--{name}", type=float, default=0.0, help=hlp)
        ap.add_argument(f"--up-{name}", dest=f"up_{name}", type=float, help="companion -> SITL only")
        ap.add_argument(f"--down-{name}", dest=f"down_{name}", type=float, help="SITL -> companion only")
    for name in ("delay_ms", "jitter_ms"):
        opt = name.replace("_", "-")
        ap.add_argument(f"--{opt}", dest=name, type=float, default=0.0)
        ap.add_argument(f"--up-{opt}", dest=f"up_{name}", type=float)
        ap.add_argument(f"--down-{opt}", dest=f"down_{name}", type=float)
    ap.add_argument("--cut", action="append", default=[], metavar="START:DUR",
                    help="cut both directions at START s after the proxy started, for DUR s")
    ap.add_argument("--cut-after-offboard", action="append", default=[], metavar="AFTER:DUR",
                    help="cut both directions AFTER s after the SITL reported OFFBOARD, for DUR s")
    ap.add_argument("--stats", metavar="FILE", help="write the counters as JSON on exit")
    ap.add_argument("--duration", type=float, help="exit after this many seconds")
    return ap


def _pairs(items: list[str], opt: str) -> list[tuple[float, float]]:
    out = []
    for s in items:
        a, sep, b = s.partition(":")
        try:
            out.append((float(a), float(b)))
        except ValueError:
            raise SystemExit(f"{opt}: expected START:DUR in seconds, got {s!r}") from None
        if not sep:
            raise SystemExit(f"{opt}: expected START:DUR in seconds, got {s!r}")
    return out


async def _amain(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    proxy = UdpFaultProxy(args.listen, args.sitl, args.companion, uplink=_spec(args, "up"),
                          downlink=_spec(args, "down"), rng=rng)
    await proxy.start()
    for a, d in _pairs(args.cut, "--cut"):
        proxy.cut(a, d)
    proxy.phase_cuts = _pairs(args.cut_after_offboard, "--cut-after-offboard")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    try:
        if args.duration is not None:
            try:
                await asyncio.wait_for(stop.wait(), args.duration)
            except asyncio.TimeoutError:
                pass
        else:
            await stop.wait()
    finally:
        proxy.close()
        if args.stats:
            with open(args.stats, "w", encoding="utf-8") as fh:
                json.dump(proxy.stats(), fh, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    try:
        return asyncio.run(_amain(args))
    except OSError as exc:
        print(f"faultproxy: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
