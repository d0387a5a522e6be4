"""A virtual Hokuyo URG-04LX, sans-I/O, speaking SCIP 2.0 like the real one.

Like :class:`oi.virtual_create2.VirtualCreate2` it is driven from outside: ``receive(bytes)`` for what
the host sends, ``step(dt)`` to let simulated time pass, ``output()`` for what the sensor
sends back.  The world supplies ``range_fn(angles_rad) -> ranges_mm``: a vectorised ray-cast
from the sensor's current pose (angles in the sensor frame, CCW, 0 straight ahead; ``inf`` or
``nan`` where nothing is hit).

Facts (``docs/scip-notes.md`` §7, Hokuyo data sheet): 1024 steps per turn, steps
44..725 measurable (682 values, front = 384), 600 rpm (one scan per 100 ms), 20..5600 mm;
accuracy ±10 mm up to 1 m and ±1 % of the distance beyond; values below 20 are error codes.
The motor turns from power-on, so scans start at fixed 100 ms phases; a scan's data is ready
once the mirror has passed step 768 (75.1 ms after its step-0 time stamp).  Each revolution is
ray-cast at one pose (no motion distortion within the 70 ms sweep).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from controller.lidar.scip_device import DeviceIdentity, Request, ScipServer

ARES = 1024
AMIN = 44
AMAX = 725
AFRT = 384
STEP_MAX = 768  # last step a request may name ("Step D")
DMIN_MM = 20
DMAX_MM = 5600
SCAN_RPM = 600
SCAN_PERIOD_US = 60_000_000 // SCAN_RPM  # 100 000 µs
# Data of a revolution is complete once step 768 has been measured.
READY_AFTER_US = math.ceil((STEP_MAX + 1) * SCAN_PERIOD_US / ARES)
# The front beam (AFRT), the middle of the sweep, is measured this long after step 0.
FRONT_AFTER_US = round(AFRT * SCAN_PERIOD_US / ARES)

# Error codes the URG-04LX puts in place of a distance (§6).
CODE_FAR = 0  # "possibly an object at 22 m": nothing hit at all
CODE_LOW_INTENSITY = 1  # weak echo (dark or glancing surface)
CODE_BEYOND_RANGE = 6  # "others / possibly 5.7 m": an object just past DMAX
CODE_NON_MEASURABLE = 19  # too close, or a step outside the 44..725 window

RangeFn = Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]


def urg04lx_identity(serial: str = "H0614967") -> DeviceIdentity:
    """VV/PP/II strings of a Classic URG-04LX as captured (docs/scip-notes.md §9, E1-E3)."""
    return DeviceIdentity(
        version={
            "VEND": "Hokuyo Automatic Co.,Ltd.",
            "PROD": "SOKUIKI Sensor URG-04LX",
            "FIRM": "3.1.00(18/Jan./2007)",
            "PROT": "SCIP 2.0",
            "SERI": serial,
        },
        parameters={
            "MODL": "URG-04LX(Hokuyo Automatic Co.,Ltd.)",
            "DMIN": str(DMIN_MM),
            "DMAX": str(DMAX_MM),
            "ARES": str(ARES),
            "AMIN": str(AMIN),
            "AMAX": str(AMAX),
            "AFRT": str(AFRT),
            "SCAN": str(SCAN_RPM),
        },
        state={
            "MODL": "URG-04LX(Hokuyo Automatic Co.,Ltd.)",
            "SCSP": "Initial(600[rpm])<-Default setting by user",
            "SBPS": "19200[bps]<-Default setting by user",
            "STAT": "Sensor works well.",
        },
    )


def step_angles(first: int = AMIN, last: int = AMAX) -> npt.NDArray[np.float64]:
    """Sensor-frame angle of each step, radians CCW from the front step."""
    return (np.arange(first, last + 1, dtype=np.float64) - AFRT) * (2.0 * np.pi / ARES)


class VirtualURG04LX:
    """A URG-04LX whose beams are answered by ``range_fn``; deterministic for a seed."""

    def __init__(
        self,
        range_fn: RangeFn,
        *,
        seed: int = 0,
        noise_mm: float = 10.0,
        noise_frac: float = 0.01,
        dropout: float = 0.0,
        serial: str = "H0614967",
    ) -> None:
        if not (math.isfinite(noise_mm) and noise_mm >= 0):
            raise ValueError(f"noise_mm must be a finite value >= 0, got {noise_mm!r}")
        if not (math.isfinite(noise_frac) and 0 <= noise_frac < 1):
            raise ValueError(f"noise_frac must be in [0, 1), got {noise_frac!r}")
        if not 0 <= dropout <= 1:
            raise ValueError(f"dropout must be in [0, 1], got {dropout!r}")
        self.range_fn = range_fn
        self.noise_mm = float(noise_mm)
        self.noise_frac = float(noise_frac)
        self.dropout = float(dropout)
        self.server = ScipServer(urg04lx_identity(serial), max_step=STEP_MAX)
        self._rng = np.random.default_rng(seed)
        self._angles = step_angles()
        self._t_us = 0  # integer µs since power-on: scan phases stay exact over hours
        self.scans_measured = 0  # revolutions sent
        self.revolutions_taken = 0  # revolutions measured (at their front beam)
        # A revolution is taken whole at the instant of its front beam (the middle of the
        # sweep, what a host reads the scan's time as) and sent once it is complete.
        self._held: tuple[int, npt.NDArray[np.int64]] | None = None

    # -- time -------------------------------------------------------------------------------
    @property
    def uptime(self) -> float:
        """Seconds since power-on."""
        return self._t_us / 1e6

    def time_to_next_scan(self) -> float | None:
        """Seconds until the next revolution's data is ready, or None while the laser is off."""
        if not self.server.laser_on:
            return None
        return (self._next_ready_us(self._t_us) - self._t_us) / 1e6

    @staticmethod
    def _next_ready_us(t_us: int) -> int:
        """First ready time strictly after ``t_us``."""
        k = (t_us - READY_AFTER_US) // SCAN_PERIOD_US + 1
        return k * SCAN_PERIOD_US + READY_AFTER_US

    def step(self, dt: float) -> None:
        """Let ``dt`` seconds pass: every revolution completed meanwhile is measured and sent."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be a finite number of seconds >= 0, got {dt!r}")
        begin = self._t_us
        end = begin + round(dt * 1e6)
        ready = self._next_ready_us(begin)
        # Only a command can create a consumer, and commands arrive between steps.
        while ready <= end and self.server.has_consumers:
            self._set_time(ready)
            start_ms = (ready - READY_AFTER_US) // 1000
            if self.server.wants_scan(start_ms):
                held = self._held
                values = held[1] if held is not None and held[0] == ready else self.measure()
                self.server.on_scan(start_ms, values)
                self.scans_measured += 1
            else:
                self.server.pass_scan(start_ms)
            ready += SCAN_PERIOD_US
        if self._held is not None and self._held[0] <= end:
            self._held = None  # sent above, or nobody wanted it
        # The revolution in progress: measure it in the step its front beam passes in.
        front = ready - READY_AFTER_US + FRONT_AFTER_US
        # (Only a revolution someone wants: a stream skipping scans leaves the rest unmeasured.)
        if begin < front <= end and self.server.wants_scan((ready - READY_AFTER_US) // 1000):
            self._held = (ready, self.measure())
        self._set_time(end)

    def _set_time(self, t_us: int) -> None:
        self._t_us = t_us
        self.server.uptime_ms = t_us // 1000

    # -- bytes --------------------------------------------------------------------------------
    def receive(self, data: bytes) -> list[Request]:
        """Host → sensor bytes; returns the command lines handled."""
        return self.server.receive(data)

    def output(self) -> bytes:
        """Sensor → host bytes produced since the last call."""
        return self.server.output()

    # -- physics ------------------------------------------------------------------------------
    def measure(self) -> npt.NDArray[np.int64]:
        """One revolution: raw values for steps 0..768 (error codes where nothing measurable)."""
        self.revolutions_taken += 1
        true = np.asarray(self.range_fn(self._angles), dtype=np.float64)
        if true.shape != self._angles.shape:
            raise ValueError(f"range_fn must return shape {self._angles.shape}, got {true.shape}")
        hit = np.isfinite(true)
        all_hit = bool(hit.all())
        r = true if all_hit else np.where(hit, true, 0.0)
        # Accuracy is a bound (±10 mm to 1 m, ±1 % beyond): model it as a Gaussian with the
        # bound at 3σ, truncated at the bound so the data-sheet promise holds for every beam.
        bound = np.where(r <= 1000.0, self.noise_mm, self.noise_frac * r)
        err = self._rng.standard_normal(r.size)
        err *= bound / 3.0
        np.minimum(err, bound, out=err)
        np.maximum(err, -bound, out=err)
        err += r
        values = np.rint(err).astype(np.int64)
        far, near = values > DMAX_MM, values < DMIN_MM
        values[far] = CODE_BEYOND_RANGE
        values[near] = CODE_NON_MEASURABLE
        if not all_hit:
            values[~hit] = CODE_FAR
        if self.dropout > 0:
            lost = self._rng.random(r.size) < self.dropout
            values[lost & hit] = CODE_LOW_INTENSITY
        out = np.full(STEP_MAX + 1, CODE_NON_MEASURABLE, dtype=np.int64)
        out[AMIN : AMAX + 1] = values
        return out
