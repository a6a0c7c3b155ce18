"""Signal-map units checked against the DBC (issue 18, item 1): a map's ``unit`` is the signal's unit as the car
sends it; a known DBC unit is used when the map gives none, and one the map contradicts is an error naming both
(``override_dbc_unit`` for DBCs known to be wrong); wheel speeds may be angular (rad/s, rpm), times the rolling
radius of ``[vehicle]`` or of the input."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tvhil.errors import ConfigError
from tvhil.replay.signalmap import load_signal_map, lookup_unit

DBC = """VERSION ""

NS_ :

BS_:

BU_: CAR

BO_ 256 STEER: 8 CAR
 SG_ ANGLE : 0|16@1- (0.1,0) [-800|800] "deg" Vector__XXX

BO_ 257 MOTION: 8 CAR
 SG_ SPEED : 0|16@1+ (0.01,0) [0|300] "kmh" Vector__XXX
 SG_ YAW : 16|16@1- (0.01,0) [-100|100] "deg/s" Vector__XXX
 SG_ AY : 32|16@1- (0.001,0) [-30|30] "m/s^2" Vector__XXX

BO_ 258 WHEELS: 8 CAR
 SG_ W_RL : 0|16@1+ (0.01,0) [0|300] "rad/s" Vector__XXX
 SG_ W_RR : 16|16@1+ (0.1,0) [0|3000] "rpm" Vector__XXX
"""

BASE = """name = "unit car"
[control]
trigger = "MOTION"
{vehicle}
[inputs.steer_wheel_angle]
message = "STEER"
signal = "ANGLE"
[inputs.vehicle_speed]
message = "MOTION"
signal = "SPEED"
[inputs.ay]
message = "MOTION"
signal = "AY"
[inputs.yaw_rate]
message = "MOTION"
signal = "YAW"
{yaw}
{wheels}
"""


def _load(tmp_path: Path, yaw: str = "", wheels: str = "", vehicle: str = ""):  # type: ignore[no-untyped-def]
    dbc = tmp_path / "car.dbc"
    dbc.write_text(DBC)
    m = tmp_path / "car.toml"
    m.write_text(BASE.format(yaw=yaw, wheels=wheels, vehicle=vehicle))
    return load_signal_map(m, dbc)


def test_the_dbcs_units_are_used_when_the_map_gives_none(tmp_path: Path) -> None:
    smap = _load(tmp_path)
    assert smap.inputs["yaw_rate"].factor == pytest.approx(math.pi / 180.0)
    assert smap.inputs["vehicle_speed"].factor == pytest.approx(1.0 / 3.6)   # "kmh": a spelling DBCs use
    assert smap.inputs["steer_wheel_angle"].unit == "deg"


def test_a_map_unit_that_contradicts_the_dbc_is_an_error_naming_both(tmp_path: Path) -> None:
    """The issue's case: a yaw rate the DBC says is in deg/s, mapped as rad/s, would come out 57 times too large."""
    with pytest.raises(ConfigError) as e:
        _load(tmp_path, yaw='unit = "rad/s"')
    msg = str(e.value)
    assert "'rad/s'" in msg and "'deg/s'" in msg and "MOTION.YAW" in msg and "57.3 x" in msg
    assert "override_dbc_unit" in msg


def test_the_override_trusts_the_map_over_a_wrong_dbc(tmp_path: Path) -> None:
    smap = _load(tmp_path, yaw='unit = "rad/s"\noverride_dbc_unit = true')
    assert smap.inputs["yaw_rate"].factor == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="needs the 'unit'"):
        _load(tmp_path, yaw="override_dbc_unit = true")


def test_an_agreeing_unit_in_another_spelling_is_fine(tmp_path: Path) -> None:
    smap = _load(tmp_path, yaw='unit = "°/s"')
    assert smap.inputs["yaw_rate"].factor == pytest.approx(math.pi / 180.0)


WHEELS = """[inputs.wheel_speed_rl]
message = "WHEELS"
signal = "W_RL"
{rl}
[inputs.wheel_speed_rr]
message = "WHEELS"
signal = "W_RR"
{rr}
"""


def test_angular_wheel_speeds_need_a_radius(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        _load(tmp_path, wheels=WHEELS.format(rl="", rr=""))
    assert "rolling_radius_m" in str(e.value) and "radius_m" in str(e.value) and "wheel_speed_rl" in str(e.value)


def test_angular_wheel_speeds_times_the_rolling_radius(tmp_path: Path) -> None:
    """rad/s from the DBC times [vehicle] rolling_radius_m; rpm with the input's own radius_m."""
    smap = _load(tmp_path, wheels=WHEELS.format(rl="", rr="radius_m = 0.30"),
                 vehicle="[vehicle]\nrolling_radius_m = 0.35")
    assert smap.inputs["wheel_speed_rl"].factor == pytest.approx(0.35)
    assert smap.inputs["wheel_speed_rr"].factor == pytest.approx(2.0 * math.pi / 60.0 * 0.30)


def test_a_linear_unit_for_an_angular_wheel_speed_signal_is_refused(tmp_path: Path) -> None:
    """A map that says km/h where the DBC says rad/s: the classic wrong unit, caught."""
    with pytest.raises(ConfigError, match="disagrees with the DBC"):
        _load(tmp_path, wheels=WHEELS.format(rl='unit = "km/h"', rr='radius_m = 0.3'),
              vehicle="[vehicle]\nrolling_radius_m = 0.35")


def test_radius_only_for_wheel_speeds(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="radius_m"):
        _load(tmp_path, yaw="radius_m = 0.3")


@pytest.mark.parametrize("text, key", [("Deg", "deg"), ("km/hr", "km/h"), ("RPM", "rpm"), ("m/s²", "m/s^2"),
                                       ("Nm", "Nm"), ("N m", "N m")])
def test_unit_spellings(text: str, key: str) -> None:
    found = lookup_unit(text)
    assert found is not None and found[0] == key
    assert lookup_unit("furlongs/fortnight") is None
