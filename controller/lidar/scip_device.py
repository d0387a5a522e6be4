"""Implements the device side of Hokuyo SCIP 2.0 as :class:`ScipServer`.

Sans-I/O: it parses host command lines incrementally and queues replies; the virtual sensor
that owns it (:mod:`controller.lidar.urg`) keeps its clock and hands it every revolution.
The wire format is :mod:`controller.lidar.scip`; section numbers refer to
``docs/scip-notes.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller.lidar.scip import (
    LF,
    MAX_STEP_FIELD,
    MAX_TAG,
    STATUS_DATA,
    STATUS_OK,
    TAG_RE,
    TIMER_MASK,
    check_range,
    data_lines,
    encode,
    encode_int,
    info_line,
    status_line,
)

# --------------------------------------------------------------------------- device side


@dataclass(frozen=True)
class Request:
    """One host command line as the device parsed it."""

    echo: bytes  # the line as received, without terminator
    command: bytes  # two letters, or b"SCIP2.0"
    params: bytes
    tag: bytes | None


@dataclass
class _Stream:
    echo_head: bytes  # e.g. b"MD0044072501" + interval digit
    tag: bytes
    first: int
    last: int
    cluster: int
    interval: int
    remaining: int | None  # None = forever
    width: int
    since_ms: int = 0  # uptime when requested: only revolutions starting later count
    skip: int = 0


@dataclass
class DeviceIdentity:
    """What a sensor says about itself in VV, PP and II (static fields)."""

    version: dict[str, str]
    parameters: dict[str, str]
    state: dict[str, str] = field(default_factory=dict)  # II fields other than LASR/MESM/TIME


class ScipServer:
    """Device side of SCIP 2.0: parses host command lines incrementally, queues replies.

    The owner (a virtual sensor) keeps ``uptime_ms`` current and calls :meth:`on_scan` with
    the ranges of every completed revolution while :attr:`wants_scan` is true; the server
    decides which streams and pending GD/GS requests the scan answers.  Time-adjust mode,
    laser state and the timer origin (reset by RS) are protocol state and live here.
    """

    MAX_LINE = 64  # longest host line we accept before calling it garbage

    def __init__(self, identity: DeviceIdentity, *, max_step: int = 768) -> None:
        check_range("max_step", max_step, 0, MAX_STEP_FIELD)
        self.identity = identity
        self.max_step = max_step
        self.uptime_ms = 0
        self._timer_origin_ms = 0
        self.laser_on = False
        self.time_adjust = False
        self._stream: _Stream | None = None
        self._pending_gets: list[_Stream] = []
        self._in = bytearray()
        self._out = bytearray()
        self.commands = 0

    # -- state the owner reads ----------------------------------------------------------------
    @property
    def timer_ms(self) -> int:
        return (self.uptime_ms - self._timer_origin_ms) & TIMER_MASK

    @property
    def timer_origin_ms(self) -> int:
        """The uptime at the last reset (RS): the time stamps count from here."""
        return self._timer_origin_ms

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    @property
    def has_consumers(self) -> bool:
        """Is any stream or GD/GS request waiting for revolutions?"""
        return self.laser_on and (self._stream is not None or bool(self._pending_gets))

    def wants_scan(self, start_ms: int) -> bool:
        """Would a revolution whose step 0 passed at uptime ``start_ms`` be sent to anyone?

        A stream that skips scans (MD's scan interval) does not want the revolutions it skips,
        so a simulated sensor need not measure them: it calls :meth:`pass_scan` instead of
        :meth:`on_scan` for those."""
        if not self.laser_on:
            return False
        s = self._stream
        return bool(self._pending_gets) or (s is not None and start_ms >= s.since_ms and not s.skip)

    def pass_scan(self, start_ms: int) -> None:
        """A revolution went by unmeasured (:meth:`wants_scan` said no): a stream skipping
        scans counts it as one of those it skips, as :meth:`on_scan` would have."""
        s = self._stream
        if self.laser_on and s is not None and start_ms >= s.since_ms and s.skip:
            s.skip -= 1

    def output(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    # -- host → device ------------------------------------------------------------------------
    def receive(self, data: bytes) -> list[Request]:
        """Consume host bytes; handle every complete command line (LF, CR or CRLF terminated)."""
        self._in += data
        handled: list[Request] = []
        while True:
            cut = min(
                (i for i in (self._in.find(b"\n"), self._in.find(b"\r")) if i >= 0), default=-1
            )
            if cut < 0:
                if len(self._in) > self.MAX_LINE:
                    self._in.clear()
                break
            line = bytes(self._in[:cut])
            nxt = cut + 1
            if self._in[cut : cut + 2] == b"\r\n":
                nxt += 1
            del self._in[:nxt]
            if not line:
                continue  # the LF of a CR LF, or an empty line: no command
            req = self._parse(line)
            self.commands += 1
            self._handle(req)
            handled.append(req)
        return handled

    @staticmethod
    def _parse(line: bytes) -> Request:
        body, sep, tag = line.partition(b";")
        if body.startswith(b"SCIP2.0"):
            return Request(line, b"SCIP2.0", body[7:], tag if sep else None)
        return Request(line, body[:2], body[2:], tag if sep else None)

    def _reply(self, echo: bytes, status: str, body: bytes = b"") -> None:
        self._out += echo + LF + status_line(status) + body + LF

    def _handle(self, req: Request) -> None:
        cmd, p = req.command, req.params
        if req.tag is not None:
            if len(req.tag) > MAX_TAG:
                return self._reply(req.echo, "0G")
            if not TAG_RE.fullmatch(req.tag):
                return self._reply(req.echo, "0H")
        if self.time_adjust and cmd != b"TM":
            # In time-adjust mode every other command is refused (§5, TM); URGLIB reads a 0E
            # answer to QT as "the sensor is in time-adjust mode" (§10), so that is the code.
            return self._reply(req.echo, "0E")
        if cmd == b"VV" and not p:
            return self._info(req.echo, self.identity.version)
        if cmd == b"PP" and not p:
            return self._info(req.echo, self.identity.parameters)
        if cmd == b"II" and not p:
            return self._info(req.echo, self._state_fields())
        if cmd == b"BM" and not p:
            if self.laser_on:
                return self._reply(req.echo, "02")
            self.laser_on = True
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"QT" and not p:
            self._stop()
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"RS" and not p:
            self._stop()
            self._timer_origin_ms = self.uptime_ms
            return self._reply(req.echo, STATUS_OK)
        if cmd == b"TM":
            return self._time(req)
        if cmd in (b"MD", b"MS", b"GD", b"GS"):
            return self._scan_request(req)
        if cmd == b"SCIP2.0" and not p:
            return self._reply(req.echo, "0E")  # already speaking SCIP 2.0 (CAP1)
        if cmd in (b"VV", b"PP", b"II", b"BM", b"QT", b"RS", b"SCIP2.0"):
            return self._reply(req.echo, "0C")
        return self._reply(req.echo, "0E")

    def _stop(self) -> None:
        self.laser_on = False
        self._stream = None
        self._pending_gets.clear()

    def _info(self, echo: bytes, fields: Mapping[str, str]) -> None:
        body = b"".join(info_line(k, v) for k, v in fields.items())
        self._reply(echo, STATUS_OK, body)

    def _state_fields(self) -> dict[str, str]:
        st = dict(self.identity.state)
        fields = {"MODL": st.pop("MODL", self.identity.parameters.get("MODL", ""))}
        fields["LASR"] = "ON" if self.laser_on else "OFF"
        fields["SCSP"] = st.pop("SCSP", "Initial(600[rpm])<-Default setting by user")
        fields["MESM"] = (
            "Time adjust"
            if self.time_adjust
            else ("Measuring by Normal Mode" if self.laser_on else "IDLE")
        )
        fields["SBPS"] = st.pop("SBPS", "19200[bps]<-Default setting by user")
        fields["TIME"] = f"{self.timer_ms:06X}"
        fields["STAT"] = st.pop("STAT", "Sensor works well.")
        fields.update(st)
        return fields

    def _time(self, req: Request) -> None:
        code = req.params
        if code == b"0":
            if self.time_adjust:
                return self._reply(req.echo, "02")
            self._stop()
            self.time_adjust = True
            return self._reply(req.echo, STATUS_OK)
        if code == b"1":
            if not self.time_adjust:
                return self._reply(req.echo, "04")
            return self._reply(req.echo, STATUS_OK, data_lines(encode_int(self.timer_ms, 4)))
        if code == b"2":
            if not self.time_adjust:
                return self._reply(req.echo, "03")
            self.time_adjust = False
            return self._reply(req.echo, STATUS_OK)
        return self._reply(req.echo, "01")

    def _scan_request(self, req: Request) -> None:
        p, multi = req.params, req.command[0:1] == b"M"
        if len(p) != (13 if multi else 10):
            return self._reply(req.echo, "0C")
        if not p[0:4].isdigit():
            return self._reply(req.echo, "01")
        if not p[4:8].isdigit():
            return self._reply(req.echo, "02")
        if not p[8:10].isdigit():
            return self._reply(req.echo, "03")
        first, last, cluster = int(p[0:4]), int(p[4:8]), int(p[8:10])
        if last > self.max_step:
            return self._reply(req.echo, "04")
        if last < first:
            return self._reply(req.echo, "05")
        width = 3 if req.command[1:2] == b"D" else 2
        tag = b";" + req.tag if req.tag is not None else b""
        if not multi:
            if not self.laser_on:
                return self._reply(req.echo, "10")
            head = req.command + p
            self._pending_gets.append(_Stream(head, tag, first, last, cluster, 0, 1, width))
            return None
        if not p[10:11].isdigit():
            return self._reply(req.echo, "06")
        if not p[11:13].isdigit():
            return self._reply(req.echo, "07")
        interval, count = int(p[10:11]), int(p[11:13])
        # The laser switches on by itself and data comes from scans after the command (§8.1).
        self.laser_on = True
        head = req.command + p[:11]
        self._stream = _Stream(
            head, tag, first, last, cluster, interval, count or None, width, self.uptime_ms
        )
        self._reply(req.echo, STATUS_OK)
        return None

    # -- device → host: scans ---------------------------------------------------------------
    def on_scan(self, start_ms: int, ranges_mm: npt.NDArray[np.int64]) -> None:
        """A revolution completed; its step 0 passed at uptime ``start_ms``.

        ``ranges_mm[s]`` is the raw value of step ``s`` (0..max_step).  The time stamp sent
        is the timer at step 0 (§8).  GD/GS take the first revolution completed after them,
        MD/MS only revolutions that began after the command (§8.1).
        """
        if ranges_mm.shape != (self.max_step + 1,):
            raise ValueError(f"ranges_mm must have shape ({self.max_step + 1},)")
        if not self.laser_on:
            return
        stamp = encode_int((start_ms - self._timer_origin_ms) & TIMER_MASK, 4)
        for g in self._pending_gets:
            self._out += g.echo_head + g.tag + LF + status_line(STATUS_OK)
            self._out += data_lines(stamp) + self._payload(g, ranges_mm) + LF
        self._pending_gets.clear()
        s = self._stream
        if s is None or start_ms < s.since_ms:
            return
        if s.skip:
            s.skip -= 1
            return
        s.skip = s.interval
        left = 0
        if s.remaining is not None:
            s.remaining -= 1
            left = s.remaining
        self._out += s.echo_head + b"%02d" % left + s.tag + LF + status_line(STATUS_DATA)
        self._out += data_lines(stamp) + self._payload(s, ranges_mm) + LF
        if s.remaining == 0:
            # After the requested number of scans the laser goes off by itself (§8.1).
            self._stream = None
            self.laser_on = False

    @staticmethod
    def _payload(s: _Stream, ranges_mm: npt.NDArray[np.int64]) -> bytes:
        v = ranges_mm[s.first : s.last + 1]
        c = max(1, s.cluster)
        if c > 1:
            v = cluster_min(v, c)
        if s.width == 2:
            # 12 bits cannot hold the URG-04LX's 5.6 m: report such values as "no return" (0).
            v = np.where(v > 4095, 0, v)
        return data_lines(encode(v, s.width))


def cluster_min(
    values: npt.NDArray[np.int64], cluster: int, invalid_below: int = 20
) -> npt.NDArray[np.int64]:
    """Merge groups of ``cluster`` steps into the minimum valid value (§5); all-invalid → first code."""
    if cluster < 1:
        raise ValueError(f"cluster must be >= 1, got {cluster!r}")
    n = values.size
    groups = -(-n // cluster)
    pad = np.full(groups * cluster, np.iinfo(np.int64).max, dtype=np.int64)
    pad[:n] = values
    g = pad.reshape(groups, cluster)
    valid = np.where(g >= invalid_below, g, np.iinfo(np.int64).max)
    best = valid.min(axis=1)
    return np.where(best == np.iinfo(np.int64).max, g[:, 0], best)
