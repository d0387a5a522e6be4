"""The virtual Create 2's battery and charger.

A lithium pack as the stm32 firmware reports it ("initial-lithium-battery-capacity: set to
2068 mAH", "initial-lithium-battery-level: set to 1902 mAH" in the 3.7.7 boot banner), with
an open-circuit voltage over state of charge, a series resistance, first-order self-heating
and the charger's state sequence (packet 21).  The charger powers the robot in every mode
but charges the battery only when the device allows it (not in Safe or Full, OI note 2).
Signs follow packet 23: positive current charges, negative discharges.
"""

from __future__ import annotations

import math
import random

from oi.packets import ChargingState

CAPACITY_MAH = 2068.0
INITIAL_CHARGE_MAH = 1902.0

# 4S lithium-ion: ~3.2 V/cell empty to ~4.1 V/cell full.
_OCV_EMPTY_MV = 12800.0
_OCV_FULL_MV = 16400.0
_SERIES_MOHM = 120.0  # mV per A of current through the pack
_HEAT_C_PER_A = 8.0  # steady-state rise above ambient per amp
_THERMAL_TAU_S = 900.0

# The charger's sequence: a handshake wait, a slow reconditioning charge for a deeply
# discharged pack, the main charge, then a trickle that holds the pack full.
_WAITING_S = 2.0
_RECONDITION_BELOW = 0.05
_RECONDITION_MA = 300.0
_FULL_CHARGE_MA = 1500.0
_TRICKLE_ABOVE = 0.98
_TRICKLE_MA = 40.0


class Battery:
    """Charge (mAh), current (mA), voltage (mV), temperature (°C) and charging state."""

    def __init__(
        self,
        capacity_mah: float = CAPACITY_MAH,
        charge_mah: float = INITIAL_CHARGE_MAH,
        ambient_c: float = 25.0,
        rng: random.Random | None = None,
    ) -> None:
        if not (math.isfinite(capacity_mah) and 100.0 <= capacity_mah <= 65535.0):
            raise ValueError(f"capacity_mah must be in 100..65535, got {capacity_mah!r}")
        if not (math.isfinite(charge_mah) and 0.0 <= charge_mah <= capacity_mah):
            raise ValueError(f"charge_mah must be in 0..{capacity_mah:g}, got {charge_mah!r}")
        if not (math.isfinite(ambient_c) and -20.0 <= ambient_c <= 60.0):
            raise ValueError(f"ambient_c must be in -20..60, got {ambient_c!r}")
        self.capacity_mah = float(capacity_mah)
        self.charge_mah = float(charge_mah)
        self.ambient_c = float(ambient_c)
        self.temperature_c = float(ambient_c)
        self.current_ma = 0.0
        self.charging_state = ChargingState.NOT_CHARGING
        self._on_charger_s = 0.0
        self._rng = rng if rng is not None else random.Random(0)

    @property
    def soc(self) -> float:
        """State of charge, 0..1."""
        return self.charge_mah / self.capacity_mah

    @property
    def empty(self) -> bool:
        return self.charge_mah <= 0.0

    @property
    def voltage_mv(self) -> float:
        ocv = _OCV_EMPTY_MV + (_OCV_FULL_MV - _OCV_EMPTY_MV) * self.soc
        return ocv + self.current_ma * _SERIES_MOHM / 1000.0

    def interrupt(self) -> None:
        """Charging terminates at once (entering Safe or Full, spec p.7)."""
        self._on_charger_s = 0.0
        self.charging_state = ChargingState.NOT_CHARGING
        self.current_ma = min(self.current_ma, 0.0)

    def step(self, dt: float, load_ma: float, charger_present: bool, may_charge: bool) -> None:
        """Advance ``dt`` s drawing ``load_ma`` (≥ 0); the charger charges only if allowed."""
        if charger_present and may_charge:
            self._on_charger_s += dt
            charge_ma = self._charge_current()
            # The charger carries the robot's own load; the pack only takes the charge.
            self.current_ma = charge_ma
        else:
            self._on_charger_s = 0.0
            self.charging_state = ChargingState.NOT_CHARGING
            self.current_ma = -max(0.0, load_ma)
        self.charge_mah = min(
            self.capacity_mah, max(0.0, self.charge_mah + self.current_ma * dt / 3600.0)
        )
        target = self.ambient_c + _HEAT_C_PER_A * abs(self.current_ma) / 1000.0
        self.temperature_c += (target - self.temperature_c) * (1.0 - math.exp(-dt / _THERMAL_TAU_S))

    def _charge_current(self) -> float:
        if self._on_charger_s < _WAITING_S:
            self.charging_state = ChargingState.WAITING
            return 0.0
        if self.charging_state in (ChargingState.WAITING, ChargingState.NOT_CHARGING):
            self.charging_state = (
                ChargingState.RECONDITIONING
                if self.soc < _RECONDITION_BELOW
                else ChargingState.FULL_CHARGING
            )
        if self.charging_state == ChargingState.RECONDITIONING and self.soc >= _RECONDITION_BELOW:
            self.charging_state = ChargingState.FULL_CHARGING
        if self.charging_state == ChargingState.FULL_CHARGING and self.soc >= _TRICKLE_ABOVE:
            self.charging_state = ChargingState.TRICKLE_CHARGING
        if self.charging_state == ChargingState.RECONDITIONING:
            return _RECONDITION_MA
        if self.charging_state == ChargingState.FULL_CHARGING:
            return _FULL_CHARGE_MA
        return _TRICKLE_MA if self.charge_mah < self.capacity_mah else 0.0

    def reading(self) -> tuple[int, int, int, int]:
        """What packets 22–25 report: voltage mV, current mA, temperature °C, charge mAh.

        A few counts of sensor noise, drawn from the device's seeded generator.
        """
        noise_mv = _uniform_int(self._rng, -6, 6)
        noise_ma = _uniform_int(self._rng, -3, 3) if self.current_ma != 0.0 else 0
        voltage = max(0, min(65535, round(self.voltage_mv) + noise_mv))
        current = max(-32768, min(32767, round(self.current_ma) + noise_ma))
        temperature = max(-128, min(127, round(self.temperature_c)))
        charge = max(0, min(65535, math.floor(self.charge_mah)))
        return voltage, current, temperature, charge


def _uniform_int(rng: random.Random, lo: int, hi: int) -> int:
    """A uniform integer in lo..hi by rejection on just enough random bits.

    The same draws as ``rng.randint(lo, hi)`` in CPython, without its layers of Python
    calls: a reading is taken for every stream frame.
    """
    n = hi - lo + 1
    k = n.bit_length()
    r = rng.getrandbits(k)
    while r >= n:
        r = rng.getrandbits(k)
    return lo + r
