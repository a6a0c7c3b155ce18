"""The simulated car's sensor errors (delay, bias, seeded white noise, quantisation) on every sensed signal, SI.
Design notes: docs/design/sim.md."""

from __future__ import annotations

from typing import cast

import numpy as np
import numpy.typing as npt

from tvhil.config.sensors import SensorParams, SignalError
from tvhil.signals import VehicleInputs

SIGNAL_ORDER: tuple[str, ...] = (
    "steer_wheel", "steer_wheel_rate", "vehicle_speed",
    "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr",
    "yaw_rate", "ax", "ay",
)
"""The sensed signals in the order of the noise draws (and of the internal vectors)."""

N_DRAWS = len(SIGNAL_ORDER)
"""Standard normals drawn per control cycle (0 when every noise_std is zero)."""

BLOCK_CYCLES = 16
"""Control cycles of noise drawn at once: the same numbers as one draw per cycle (the generator fills a block in
order), without a draw's call per cycle; 16 costs one 6 us draw per 16 cycles, where a block of 256 stalled every
256th cycle by 70-600 us (numpy's draw and ``tolist`` on cold caches: a 1 kHz real-time car missed its deadline)."""

_SPEED_SLOTS = (2, 3, 4, 5, 6)  # indices of SIGNAL_ORDER that are magnitudes (>= 0)


def _per_slot(params: SensorParams) -> list[SignalError]:
    p = params
    return [p.steer_wheel, p.steer_wheel_rate, p.vehicle_speed] + [p.wheel_speed] * 4 + [p.yaw_rate, p.ax, p.ay]


class SensorModel:
    """Sensor errors of the simulated car, applied once per control cycle of ``control_dt_s`` seconds.

    Args:
        params: the error model of every signal, SI units (:class:`~tvhil.config.sensors.SensorParams`).
        seed: seed of the noise generator (PCG64); ``params.seed`` is only the configured default.
        control_dt_s: control period, s (a delay of N cycles is N * control_dt_s seconds).
    """

    def __init__(self, params: SensorParams, seed: int, control_dt_s: float) -> None:
        if not control_dt_s > 0:
            raise ValueError(f"control_dt_s = {control_dt_s!r} must be > 0")
        self.params = params
        self.control_dt_s = float(control_dt_s)
        self.ideal = params.is_ideal
        slots = _per_slot(params)
        self._sigma = tuple(e.noise_std for e in slots)
        self._bias = tuple(e.bias for e in slots)
        self._quantum = tuple(e.quantum for e in slots)
        self._delay = tuple(e.delay_cycles for e in slots)
        self._draws = any(s > 0.0 for s in self._sigma)
        self._depth = max(self._delay) + 1
        # every signal delayed alike (the usual case): the delayed vector is one ring entry, no per-slot gather
        self._uniform_delay = len(set(self._delay)) == 1
        self._sigma_v: npt.NDArray[np.float64] = np.array(self._sigma, dtype=np.float64)
        self._zeros: list[float] = [0.0] * N_DRAWS
        #: sigma * z of the cycles drawn ahead (one list of N_DRAWS per cycle) and the next one's index
        self._noise: list[list[float]] = []
        self._next = 0
        # (slot index, quantum) of the quantised slots
        self._quantised = tuple((i, q) for i, q in enumerate(self._quantum) if q > 0.0)
        self.seed = seed
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._ring: list[tuple[float, ...]] = []
        self._pos = 0
        self.cycles = 0

    @property
    def delay_s(self) -> tuple[float, ...]:
        """Transport delay of each slot of :data:`SIGNAL_ORDER`, s."""
        return tuple(d * self.control_dt_s for d in self._delay)

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise from ``seed`` (default: the current seed) and empty the delay lines."""
        if seed is not None:
            self.seed = seed
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._noise = []
        self._next = 0
        self._ring = []
        self._pos = 0
        self.cycles = 0

    def measure(self, true: VehicleInputs) -> VehicleInputs:
        """What the sensors report for the true inputs ``true`` of this control cycle (SI units).

        Returns ``true`` itself when the parameters are ideal (no draw, no copy).
        """
        if self.ideal:
            return true
        ws = true.wheel_speeds_mps
        x: tuple[float, ...] = (true.steer_wheel_rad, true.steer_wheel_rate_radps, true.vx_mps, ws[0], ws[1], ws[2], ws[3],
             true.yaw_rate_rps, true.ax_mps2, true.ay_mps2)
        self.cycles += 1
        depth = self._depth
        if depth > 1:
            ring = self._ring
            if not ring:
                ring.extend([x] * depth)  # at start the delay line holds the first true value
                self._pos = 0
            else:
                self._pos = pos = (self._pos + 1) % depth
                ring[pos] = x
            pos = self._pos
            delay = self._delay
            if self._uniform_delay:
                x = ring[(pos - delay[0]) % depth]
            else:
                x = tuple([ring[(pos - delay[i]) % depth][i] for i in range(N_DRAWS)])
        if self._draws:
            i = self._next
            if i == len(self._noise):
                z = self._rng.standard_normal((BLOCK_CYCLES, N_DRAWS))
                self._noise = cast(list[list[float]], (z * self._sigma_v).tolist())
                i = 0
            self._next = i + 1
            noise = self._noise[i]
        else:
            noise = self._zeros  # sigma * z with every sigma 0
        m = [xi + b + e for xi, b, e in zip(x, self._bias, noise)]
        for i, q in self._quantised:
            m[i] = round(m[i] / q) * q
        for i in _SPEED_SLOTS:
            if m[i] < 0.0:
                m[i] = 0.0
        return VehicleInputs(
            t_s=true.t_s,
            steer_wheel_rad=m[0],
            steer_wheel_rate_radps=m[1],
            vx_mps=m[2],
            wheel_speeds_mps=(m[3], m[4], m[5], m[6]),
            yaw_rate_rps=m[7],
            ax_mps2=m[8],
            ay_mps2=m[9],
            torque_sum_nm=true.torque_sum_nm,
            tv_enable=true.tv_enable,
            valid=true.valid,
        )
