"""Battery drain of the SITL vehicles, batched over vehicles, with its constants from the vehicle profile.

Current: `electronics_current` always, plus `hover_current * (thrust / weight)^1.5` while the motors run
(rotor power grows with thrust^1.5 in momentum theory). Charge integrates the current. The open-circuit
voltage per cell is piecewise linear in the state of charge through (0, empty), (0.1, critical),
(0.2, warning), (1, full): an assumption of a generic LiPo shape, placing the profile's thresholds at 10 %
and 20 % charge. The reported (terminal) voltage sags by current x internal resistance; the charge state
compares the open-circuit voltage with the thresholds, as PX4 does after its load compensation.
"""

from __future__ import annotations

import numpy as np

from flightstack.profile import VehicleProfile

SOC_KNOTS = np.array([0.0, 0.1, 0.2, 1.0])


class BatteryModel:
    def __init__(self, profile: VehicleProfile, count: int) -> None:
        b = profile.battery
        self.cells = b.cells
        self.capacity_c = b.capacity_mah * 3.6  # coulombs
        self.nominal_voltage_v = b.nominal_voltage_v * b.cells
        self.voltage_knots = np.array([b.empty_voltage_v, b.critical_voltage_v, b.warning_voltage_v, b.full_voltage_v])
        self.warning_v = b.warning_voltage_v
        self.critical_v = b.critical_voltage_v
        self.hover_current_a = b.hover_current_a
        self.electronics_current_a = b.electronics_current_a
        self.resistance_ohm = b.internal_resistance_ohm
        self.weight_n = profile.weight_n
        self.soc = np.ones(count)
        self.current_a = np.full(count, b.electronics_current_a)
        self.consumed_c = np.zeros(count)

    def step(self, dt_s: float, thrust_n: np.ndarray, motors_on: np.ndarray) -> None:
        load = np.clip(np.asarray(thrust_n) / self.weight_n, 0.0, None)
        self.current_a = self.electronics_current_a + np.where(motors_on, self.hover_current_a * load**1.5, 0.0)
        drawn = np.where(self.soc > 0, self.current_a * dt_s, 0.0)
        self.consumed_c += drawn
        self.soc = np.clip(self.soc - drawn / self.capacity_c, 0.0, 1.0)

    @property
    def open_circuit_cell_v(self) -> np.ndarray:
        return np.interp(self.soc, SOC_KNOTS, self.voltage_knots)

    @property
    def voltage_v(self) -> np.ndarray:
        """Terminal voltage of the pack under the present load."""
        return np.clip(self.open_circuit_cell_v * self.cells - self.current_a * self.resistance_ohm, 0.0, None)

    @property
    def cell_voltage_v(self) -> np.ndarray:
        return self.voltage_v / self.cells

    @property
    def consumed_mah(self) -> np.ndarray:
        return self.consumed_c / 3.6

    @property
    def consumed_energy_j(self) -> np.ndarray:
        return self.consumed_c * self.nominal_voltage_v

    @property
    def low(self) -> np.ndarray:
        return self.open_circuit_cell_v < self.warning_v

    @property
    def critical(self) -> np.ndarray:
        return self.open_circuit_cell_v < self.critical_v

    def time_remaining_s(self) -> np.ndarray:
        return np.where(self.current_a > 0, self.soc * self.capacity_c / np.maximum(self.current_a, 1e-9), 0.0)


__all__ = ["BatteryModel"]
