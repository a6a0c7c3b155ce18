"""Sensor error model of the simulated car (sim/sensors.py) and its TOML parameters (tvhil/config/sensors.py)."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats

from sim.sensors import N_DRAWS, SIGNAL_ORDER, SensorModel
from tvhil.errors import ConfigError
from tvhil.config.vehicle import default_vehicle_path
from tvhil.config.sensors import DEFAULT_SENSORS, SensorParams, SignalError, load_sensor_params
from tvhil.signals import VehicleInputs
from tvhil.tomlconf import Section, load_toml

DT = 0.01
N = 20_000  # samples for the statistics tests
ALPHA = 1e-6  # two-sided probability of a false failure (the tests are seeded, so deterministic anyway)

# The [sensors] table shipped for tvhil/data/vehicle.toml, verbatim (also /tmp/sensors_section.toml at hand-over).
SNIPPET = """\
[sensors]
# Sensor errors of the simulated car (sim/sensors.py): measured = quantise(true delayed by delay_cycles + bias + noise).
# A production ESC sensor cluster: yaw-rate/acceleration MEMS sensor in or beside the ESC unit, a GMR steering-angle
# sensor (Bosch LWS class), active wheel-speed sensors. Resolutions ("quantum") are those of the production ESC's CAN
# signals (VW MQB, commaai/opendbc opendbc/dbc/vw_mqb.dbc). Noise is white per 10 ms cycle; bias is the residual
# offset left after the ESC's own offset learning (a data sheet's lifetime offset is far larger). Where a source
# gives a range or only a component figure, the value is a chosen typical one and says so. A missing table or key
# takes these defaults; ideal sensors need every number set to 0.
seed = 1                      # default seed of the noise (PCG64); a run can override it

[sensors.steer_wheel]
noise_std_deg = 0.05          # chosen: half the 0.1 deg resolution (GMR angle sensing is smooth; no data-sheet noise figure found)
bias_deg = 1.0                # chosen typical: residual steering-angle zero offset after end-of-line zeroing / ESC straight-ahead learning (sensors are re-zeroed whenever a service "SAS calibration" is done)
quantum_deg = 0.1             # Bosch LWS 5: angle stored at 0.1 deg resolution (Bosch press text, ae-plus.com "kt-brakes-news8"); VW MQB LWI_Lenkradwinkel 0.1 deg/bit
delay_cycles = 1              # LWS sends on CAN at 100 Hz (Bosch Motorsport LWS, CAN 500 kbaud, 100 Hz): up to one 10 ms cycle old

[sensors.steer_wheel_rate]
noise_std_degps = 2.0         # chosen: the rate is differenced from the 0.1 deg angle inside the sensor; half a 4 deg/s step
bias_degps = 0.0              # a rate differenced from an angle has no offset
quantum_degps = 4.0           # Bosch LWS data sheet: angular speed 0..1,016 deg/s in one CAN byte (LWS_SPEED) = 4 deg/s per bit; VW MQB LWI_Lenkradw_Geschw is 5 deg/s per bit
delay_cycles = 1              # same frame as the angle

[sensors.vehicle_speed]
noise_std_kph = 0.05          # chosen: ESC reference speed is filtered from four wheel speeds (noise ~ wheel noise / 2)
bias_kph = 0.0                # tyre-radius error is a scale factor (1-2 %), not an offset: not modelled
quantum_kph = 0.01            # VW MQB ESP_v_Signal 0.01 km/h per bit (opendbc vw_mqb.dbc); tvhil.dbc VEHICLE_SPEED is also 0.01 km/h
delay_cycles = 1              # computed in the ESC from the previous cycle's wheel speeds

[sensors.wheel_speed]
noise_std_kph = 0.1           # chosen typical: period measurement on a 44-48 tooth tone wheel (Hyundai 44, Toyota 48 teeth, service manuals); tooth-pitch error of ~0.1-0.5 % of speed at 80 km/h
bias_kph = 0.0                # tyre-radius differences are scale factors, not offsets: not modelled
quantum_kph = 0.0075          # VW MQB ESP_VL/VR/HL/HR_Radgeschw_02 0.0075 km/h per bit (opendbc vw_mqb.dbc); tvhil.dbc carries 0.05 km/h on the bus
delay_cycles = 1              # edge-period measurement over the last cycle

[sensors.yaw_rate]
noise_std_degps = 0.1         # Bosch MEMS gyro noise density 0.014 deg/s/sqrt(Hz) (BMG160 in the Bosch CISS manual, sec. 4.11.2) x sqrt(pi/2 x 40 Hz filter) = 0.11 deg/s; ESC yaw sensors cut off at 45-60 Hz (Hyundai yaw-rate sensor spec)
bias_degps = 0.3              # chosen typical residual after the ESC's standstill offset learning; raw offset allowed over life and temperature is 3.75 deg/s (Hyundai ESP yaw-rate sensor spec), Bosch CISS +-1 deg/s typical over life
quantum_degps = 0.01          # VW MQB ESP_Gierrate 0.01 deg/s per bit (opendbc vw_mqb.dbc), = tvhil.dbc YAW_RATE; Bosch Motorsport MM7.10 "absolute physical resolution" is 0.1 deg/s
delay_cycles = 1              # sensor low-pass (~40-60 Hz, a few ms group delay) plus the 10 ms CAN cycle

[sensors.ax]
noise_std_mps2 = 0.01         # Bosch MEMS accelerometer noise density 120 ug/sqrt(Hz) (BMA280 in the Bosch CISS manual, sec. 4.11.1) x sqrt(pi/2 x 40 Hz) = 0.95 mg; road-induced body vibration not included
bias_mps2 = 0.1               # chosen typical residual offset (~0.01 g, mounting tilt and chip offset after learning); raw offset allowed is +-0.09 g (Hyundai lateral-G sensor spec), Bosch CISS +-50 mg typical over life
quantum_mps2 = 0.03125        # VW MQB ESP_Laengsbeschl 0.03125 m/s^2 per bit (opendbc vw_mqb.dbc)
delay_cycles = 1              # same IMU frame as the yaw rate

[sensors.ay]
noise_std_mps2 = 0.01         # as ax (BMA280 noise density, 40 Hz filter: Hyundai lateral-G sensor cut-off typ. 40 Hz)
bias_mps2 = 0.1               # as ax: chosen ~0.01 g residual of the +-0.09 g raw offset (Hyundai lateral-G sensor spec)
quantum_mps2 = 0.0981         # VW MQB ESP_Querbeschleunigung 0.01 g per bit (opendbc vw_mqb.dbc) = 0.0981 m/s^2; tvhil.dbc ACCEL_Y is finer (0.01 m/s^2)
delay_cycles = 1              # same IMU frame as the yaw rate
"""

SIGNALS = ("steer_wheel", "steer_wheel_rate", "vehicle_speed", "wheel_speed", "yaw_rate", "ax", "ay")
# slots of SIGNAL_ORDER fed by each SensorParams field
SLOTS = {"steer_wheel": (0,), "steer_wheel_rate": (1,), "vehicle_speed": (2,), "wheel_speed": (3, 4, 5, 6),
         "yaw_rate": (7,), "ax": (8,), "ay": (9,)}

TRUE = VehicleInputs(t_s=1.23, steer_wheel_rad=0.2, steer_wheel_rate_radps=-0.5, vx_mps=22.0,
                     wheel_speeds_mps=(22.1, 21.9, 22.3, 21.7), yaw_rate_rps=0.15, ax_mps2=-0.4, ay_mps2=3.2,
                     torque_sum_nm=812.5, tv_enable=False, valid=False)


def vec(v: VehicleInputs) -> list[float]:
    """The sensed signals of ``v`` in SIGNAL_ORDER."""
    return [v.steer_wheel_rad, v.steer_wheel_rate_radps, v.vx_mps, *v.wheel_speeds_mps, v.yaw_rate_rps, v.ax_mps2,
            v.ay_mps2]


def only(**errors: Any) -> SensorParams:
    """Ideal sensors except the named signals."""
    return replace(SensorParams.ideal(), **errors)


def run(params: SensorParams, seed: int = 7, n: int = N, true: VehicleInputs = TRUE) -> np.ndarray:
    model = SensorModel(params, seed, DT)
    return np.array([vec(model.measure(true)) for _ in range(n)])


def ramp(k: int) -> VehicleInputs:
    """Inputs that change every cycle (all signals distinct, speeds positive)."""
    x = float(k)
    return VehicleInputs(t_s=k * DT, steer_wheel_rad=0.001 * x, steer_wheel_rate_radps=0.002 * x, vx_mps=10 + 0.01 * x,
                         wheel_speeds_mps=(10 + 0.011 * x, 10 + 0.012 * x, 10 + 0.013 * x, 10 + 0.014 * x),
                         yaw_rate_rps=0.0003 * x, ax_mps2=0.004 * x, ay_mps2=0.005 * x, torque_sum_nm=x)


def sensors_section(tmp_path: Path, text: str) -> Section:
    p = tmp_path / "v.toml"
    p.write_text(text, encoding="utf-8")
    return Section(load_toml(p), str(p)).table("sensors", required=False)


# --- the model -------------------------------------------------------------------------------------------------------

def test_ideal_is_identity_without_draws() -> None:
    model = SensorModel(SensorParams.ideal(), 3, DT)
    state = model._rng.bit_generator.state
    for _ in range(5):
        assert model.measure(TRUE) is TRUE
    assert model._rng.bit_generator.state == state
    assert SensorParams.ideal().is_ideal and not DEFAULT_SENSORS.is_ideal


@pytest.mark.parametrize("name", SIGNALS)
def test_noise_std_within_chi_square_bound(name: str) -> None:
    sigma = 0.37
    z = run(only(**{name: SignalError(noise_std=sigma)}), true=replace(TRUE, vx_mps=50.0,
                                                                         wheel_speeds_mps=(50.0,) * 4))
    truth = np.array(vec(replace(TRUE, vx_mps=50.0, wheel_speeds_mps=(50.0,) * 4)))
    lo = math.sqrt(stats.chi2.ppf(ALPHA / 2, N - 1) / (N - 1)) * sigma
    hi = math.sqrt(stats.chi2.ppf(1 - ALPHA / 2, N - 1) / (N - 1)) * sigma
    for i in range(N_DRAWS):
        col = z[:, i]
        if i in SLOTS[name]:
            s = float(np.std(col, ddof=1))
            assert lo < s < hi, (SIGNAL_ORDER[i], s, lo, hi)
            assert abs(float(np.mean(col)) - truth[i]) < 5 * sigma / math.sqrt(N)
        else:
            assert np.all(col == truth[i]), SIGNAL_ORDER[i]  # other signals untouched


def test_wheel_noise_independent_per_wheel() -> None:
    z = run(only(wheel_speed=SignalError(noise_std=0.2)), true=replace(TRUE, wheel_speeds_mps=(30.0,) * 4))
    r = np.corrcoef(z[:, 3:7].T)
    off = r[~np.eye(4, dtype=bool)]
    assert np.all(np.abs(off) < 5 / math.sqrt(N)), r


@pytest.mark.parametrize("name", SIGNALS)
def test_bias_is_the_mean_offset(name: str) -> None:
    bias, sigma = 0.05, 0.02
    z = run(only(**{name: SignalError(noise_std=sigma, bias=bias)}))
    truth = vec(TRUE)
    for i in SLOTS[name]:
        assert abs(float(np.mean(z[:, i])) - (truth[i] + bias)) < 5 * sigma / math.sqrt(N)
    exact = run(only(**{name: SignalError(bias=-bias)}), n=3)
    for i in SLOTS[name]:
        assert np.all(exact[:, i] == truth[i] - bias)


@pytest.mark.parametrize("name", SIGNALS)
def test_quantisation_grid(name: str) -> None:
    q = 0.03
    z = run(only(**{name: SignalError(noise_std=0.1, quantum=q)}), n=2000)
    for i in SLOTS[name]:
        steps = z[:, i] / q
        assert np.all(np.abs(steps - np.round(steps)) < 1e-9)
    model = SensorModel(only(**{name: SignalError(quantum=q)}), 1, DT)
    for k in range(300):
        t, m = vec(ramp(k)), vec(model.measure(ramp(k)))
        for i in SLOTS[name]:
            assert abs(m[i] - t[i]) <= q / 2 + 1e-12
            assert m[i] == round(t[i] / q) * q


@pytest.mark.parametrize("delay", [1, 2, 5])
def test_delay_exactly_n_cycles(delay: int) -> None:
    e = SignalError(delay_cycles=delay)
    model = SensorModel(SensorParams(*(e,) * 7), 1, DT)
    for k in range(40):
        got = model.measure(ramp(k))
        assert vec(got) == vec(ramp(max(k - delay, 0)))  # at start the line holds the first true value
        assert got.t_s == ramp(k).t_s and got.torque_sum_nm == float(k)  # pass-through is not delayed
    assert model.delay_s == (delay * DT,) * N_DRAWS


def test_delay_per_signal() -> None:
    delays = {"steer_wheel": 0, "steer_wheel_rate": 1, "vehicle_speed": 2, "wheel_speed": 3, "yaw_rate": 4, "ax": 0,
              "ay": 7}
    model = SensorModel(only(**{k: SignalError(delay_cycles=d) for k, d in delays.items()}), 1, DT)
    for k in range(30):
        m = vec(model.measure(ramp(k)))
        for name, d in delays.items():
            for i in SLOTS[name]:
                assert m[i] == vec(ramp(max(k - d, 0)))[i], (k, SIGNAL_ORDER[i])


def test_same_seed_same_sequence_different_seed_different() -> None:
    a, b, c = run(DEFAULT_SENSORS, seed=11, n=500), run(DEFAULT_SENSORS, seed=11, n=500), run(DEFAULT_SENSORS, 12, 500)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    model = SensorModel(DEFAULT_SENSORS, 11, DT)
    first = [vec(model.measure(TRUE)) for _ in range(50)]
    model.reset()
    assert [vec(model.measure(TRUE)) for _ in range(50)] == first
    model.reset(12)
    assert np.array_equal(np.array([vec(model.measure(TRUE)) for _ in range(500)]), c)


def test_noise_is_the_generators_sequence_whatever_the_block() -> None:
    """The noise of cycle k is the generator's k-th row of standard normals times sigma, as one draw of the whole
    run would give: drawing BLOCK_CYCLES rows at a time (a short block keeps a real-time cycle from stalling on a
    long draw) changes no number. 1,000 cycles: not a multiple of the block."""
    sigma = [0.01, 0.02, 0.03, 0.04, 0.04, 0.04, 0.04, 0.05, 0.06, 0.07]  # in SIGNAL_ORDER (one wheel-speed model)
    params = only(steer_wheel=SignalError(noise_std=0.01), steer_wheel_rate=SignalError(noise_std=0.02),
                  vehicle_speed=SignalError(noise_std=0.03), wheel_speed=SignalError(noise_std=0.04),
                  yaw_rate=SignalError(noise_std=0.05), ax=SignalError(noise_std=0.06), ay=SignalError(noise_std=0.07))
    z = np.random.Generator(np.random.PCG64(3)).standard_normal((1000, N_DRAWS))
    assert np.array_equal(run(params, seed=3, n=1000), np.array(vec(TRUE)) + z * np.array(sigma))


def test_same_seed_same_sequence_across_processes() -> None:
    code = ("from sim.sensors import SensorModel; from tvhil.config.sensors import DEFAULT_SENSORS;"
            "from tests.test_sensors import TRUE, vec; m = SensorModel(DEFAULT_SENSORS, 5, 0.01);"
            "print(repr([vec(m.measure(TRUE)) for _ in range(20)]))")
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root).stdout
    model = SensorModel(DEFAULT_SENSORS, 5, DT)
    assert out.strip() == repr([vec(model.measure(TRUE)) for _ in range(20)])


def test_draw_order_fixed_one_sigma_does_not_shift_another() -> None:
    ay = SignalError(noise_std=0.1)
    a = run(only(ay=ay), n=200)
    b = run(only(ay=ay, yaw_rate=SignalError(noise_std=0.5), steer_wheel=SignalError(noise_std=0.01)), n=200)
    assert np.array_equal(a[:, 9], b[:, 9])


def test_pass_through_fields_and_speed_clamp() -> None:
    slow = replace(TRUE, vx_mps=0.0, wheel_speeds_mps=(0.0,) * 4)
    model = SensorModel(only(vehicle_speed=SignalError(noise_std=1.0), wheel_speed=SignalError(noise_std=1.0)), 2, DT)
    for _ in range(200):
        m = model.measure(slow)
        assert (m.t_s, m.torque_sum_nm, m.tv_enable, m.valid) == (TRUE.t_s, 812.5, False, False)
        assert m.vx_mps >= 0.0 and min(m.wheel_speeds_mps) >= 0.0
        assert isinstance(m.wheel_speeds_mps, tuple) and len(m.wheel_speeds_mps) == 4
        assert all(type(x) is float for x in vec(m))


def test_with_noise_scale() -> None:
    p = DEFAULT_SENSORS.with_noise_scale(2.0)
    assert p.yaw_rate.noise_std == 2 * DEFAULT_SENSORS.yaw_rate.noise_std
    assert p.yaw_rate.bias == DEFAULT_SENSORS.yaw_rate.bias and p.seed == DEFAULT_SENSORS.seed
    assert DEFAULT_SENSORS.with_noise_scale(0.0).signals()["ay"].noise_std == 0.0
    with pytest.raises(ValueError):
        DEFAULT_SENSORS.with_noise_scale(-1.0)


def test_signal_error_checks_itself() -> None:
    for bad in ({"noise_std": -1.0}, {"quantum": -0.1}, {"bias": math.nan}, {"delay_cycles": -1},
                {"delay_cycles": 1.5}, {"delay_cycles": True}):
        with pytest.raises(ValueError):
            SignalError(**bad)


# --- TOML --------------------------------------------------------------------------------------------------------------

def test_defaults_equal_an_empty_table(tmp_path: Path) -> None:
    assert load_sensor_params(sensors_section(tmp_path, "")) == DEFAULT_SENSORS
    assert load_sensor_params(sensors_section(tmp_path, "[sensors]\n")) == DEFAULT_SENSORS


def test_shipped_snippet_gives_the_defaults(tmp_path: Path) -> None:
    assert load_sensor_params(sensors_section(tmp_path, SNIPPET)) == DEFAULT_SENSORS


def test_vehicle_toml_sensors_table_matches_defaults() -> None:
    data = load_toml(default_vehicle_path())
    if "sensors" not in data:
        pytest.skip("tvhil/data/vehicle.toml has no [sensors] table yet")
    assert load_sensor_params(Section(data, "vehicle.toml").table("sensors")) == DEFAULT_SENSORS


def test_toml_units_are_converted(tmp_path: Path) -> None:
    p = load_sensor_params(sensors_section(tmp_path, """
[sensors]
seed = 42
[sensors.yaw_rate]
noise_std_degps = 0.2
bias_degps = -0.5
quantum_degps = 0
delay_cycles = 3
[sensors.wheel_speed]
noise_std_kph = 3.6
"""))
    assert p.seed == 42
    assert p.yaw_rate == SignalError(0.2 * math.pi / 180, -0.5 * math.pi / 180, 0.0, 3)
    assert p.wheel_speed.noise_std == pytest.approx(1.0)
    assert p.wheel_speed.quantum == DEFAULT_SENSORS.wheel_speed.quantum  # missing key: default
    assert p.ax == DEFAULT_SENSORS.ax  # missing sub-table: default


@pytest.mark.parametrize(("text", "key"), [
    ("[sensors.yaw_rate]\nnoise_std_dps = 0.1\n", "sensors.yaw_rate.noise_std_dps"),  # typo in a unit
    ("[sensors.gyro]\nnoise_std_degps = 0.1\n", "sensors.gyro"),  # unknown signal
    ("[sensors]\nsed = 3\n", "sensors.sed"),
    ("[sensors.ay]\nnoise_std_mps2 = -0.1\n", "sensors.ay.noise_std_mps2"),
    ("[sensors.ay]\nnoise_std_mps2 = nan\n", "sensors.ay.noise_std_mps2"),
    ("[sensors.ax]\nbias_mps2 = inf\n", "sensors.ax.bias_mps2"),
    ("[sensors.ax]\nbias_mps2 = 1e6\n", "sensors.ax.bias_mps2"),
    ("[sensors.steer_wheel]\nquantum_deg = \"0.1\"\n", "sensors.steer_wheel.quantum_deg"),
    ("[sensors.steer_wheel]\nquantum_deg = -0.1\n", "sensors.steer_wheel.quantum_deg"),
    ("[sensors.vehicle_speed]\ndelay_cycles = 1.5\n", "sensors.vehicle_speed.delay_cycles"),
    ("[sensors.vehicle_speed]\ndelay_cycles = -1\n", "sensors.vehicle_speed.delay_cycles"),
    ("[sensors.wheel_speed]\ndelay_cycles = true\n", "sensors.wheel_speed.delay_cycles"),
    ("[sensors]\nseed = -1\n", "sensors.seed"),
    ("[sensors]\nseed = 1.0\n", "sensors.seed"),
    ("[sensors]\nyaw_rate = 0.1\n", "sensors.yaw_rate"),  # a number where a table belongs
])
def test_bad_keys_name_the_key_and_file(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_sensor_params(sensors_section(tmp_path, text))
    msg = str(exc.value)
    assert f"'{key}'" in msg and str(tmp_path / "v.toml") in msg, msg
