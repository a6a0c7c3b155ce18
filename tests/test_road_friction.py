"""Road friction: split (LEFT/RIGHT) and changing mu along time or along the path, in --mu, Scenario and sweeps."""

from __future__ import annotations

import math

import pytest

from sim.scenario import Scenario
from sim.schedule import RoadFriction, Schedule
from tvhil.lab.sweep.spec import mu_min, parse_spec
from tvhil.errors import ConfigError, UsageError
from tvhil.config.vehicle import VehicleParams


def _parse(text: str) -> RoadFriction:
    return RoadFriction.parse(text, "--mu")


# ------------------------------------------------------------------------------------------------- forms
def test_number_is_both_sides_constant() -> None:
    rf = _parse("0.8")
    assert rf.at(0.0) == (0.8, 0.8) and rf.at(123.0, 456.0) == (0.8, 0.8)
    assert rf.constant and not rf.split and not rf.by_distance
    assert rf.min() == rf.max() == 0.8
    assert str(rf) == "0.8"


def test_time_schedule_interpolates_and_holds_outside() -> None:
    rf = _parse("0:1.0,2.5:0.3")
    assert rf.at(0.0) == (1.0, 1.0)
    left, right = rf.at(1.25)
    assert left == right == pytest.approx(0.65)
    assert rf.at(-1.0) == (1.0, 1.0) and rf.at(10.0) == (0.3, 0.3)
    assert rf.at(1.25, 1000.0) == rf.at(1.25)  # a time schedule ignores the distance
    assert not rf.constant and not rf.split
    assert (rf.min(), rf.max()) == (0.3, 1.0)
    assert str(rf) == "0:1,2.5:0.3"


def test_unordered_points_are_sorted_and_spaces_ignored() -> None:
    rf = _parse(" 2.5:0.3, 0:1.0 / 0.9 ")
    assert rf.at(0.0) == (1.0, 0.9) and rf.at(5.0) == (0.3, 0.9)


def test_split_constant() -> None:
    rf = _parse("0.2/1.0")
    assert rf.at(3.0) == (0.2, 1.0)
    assert rf.split and rf.constant
    assert rf.min() == 0.2 and rf.max() == 1.0
    assert str(rf) == "0.2/1"


def test_split_with_a_schedule_on_one_side() -> None:
    rf = _parse("0:1.0,3:0.2/1.0")
    assert rf.at(0.0) == (1.0, 1.0)
    left, right = rf.at(1.5)
    assert left == pytest.approx(0.6) and right == 1.0
    assert rf.at(4.0) == (0.2, 1.0)
    assert rf.split and not rf.constant and rf.min() == 0.2


def test_equal_sides_written_differently_are_not_split() -> None:
    assert not _parse("0:1,2:1/1").split
    assert not _parse("0:1,2:0.5/0:1,1:0.75,2:0.5").split
    assert _parse("0:1,2:0.5/0:1,1:0.7,2:0.5").split


def test_distance_schedule() -> None:
    rf = _parse("x:0:1.0,50:0.3")
    assert rf.by_distance and not rf.split
    assert rf.at(100.0, 0.0) == (1.0, 1.0)  # time does not matter, only the distance travelled
    left, right = rf.at(0.0, 25.0)
    assert left == right == pytest.approx(0.65)
    assert rf.at(0.0, 80.0) == (0.3, 0.3)
    assert rf.at(7.0) == (1.0, 1.0)  # s defaults to 0 (the start)
    assert str(rf) == "x:0:1,50:0.3"


def test_distance_on_one_side_time_on_the_other() -> None:
    rf = _parse("x:0:1.0,50:0.3/0:1,2:0.5")
    assert rf.at(1.0, 25.0) == pytest.approx((0.65, 0.75))
    assert rf.split and rf.by_distance and rf.min() == 0.3


@pytest.mark.parametrize("text", ["0.8", "0:1.0,2.5:0.3", "0.2/1.0", "0:1.0,3:0.2/1.0", "x:0:1.0,50:0.3",
                                  "x:0:1.0,50:0.3/0.9", "1/x:10:0.5,20:1.25", "0.123456789"])
def test_text_round_trips(text: str) -> None:
    rf = _parse(text)
    again = _parse(str(rf))
    assert again == rf and str(again) == str(rf)
    for t, s in [(0.0, 0.0), (1.7, 12.0), (3.3, 40.0), (9.0, 99.0)]:
        assert again.at(t, s) == rf.at(t, s)


def test_uniform() -> None:
    assert RoadFriction.uniform(0.7).at(5.0) == (0.7, 0.7)
    sched = Schedule([(0.0, 1.0), (2.0, 0.5)])
    rf = RoadFriction.uniform(sched)
    assert rf.at(1.0) == (0.75, 0.75) and not rf.split and not rf.constant


def test_single_mu_view_for_uniform_roads_only() -> None:
    """A uniform road still reads as one mu per time (code that takes a Schedule); a split one refuses."""
    assert _parse("0:1.0,2:0.5")(1.0) == pytest.approx(0.75)
    assert _parse("0.6")(3.0) == 0.6
    with pytest.raises(UsageError, match="split"):
        _parse("0.2/1.0")(0.0)
    with pytest.raises(UsageError, match="distance"):
        _parse("x:0:1,10:0.5")(0.0)


# ------------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "expected"),
        ("slippery", "expected"),
        ("0.2/1.0/0.5", "one '/'"),
        ("0.2/", "expected"),
        ("/0.2", "expected"),
        ("3", "(0, 2]"),
        ("0", "(0, 2]"),
        ("-0.1", "(0, 2]"),
        ("nan", "(0, 2]"),
        ("inf", "(0, 2]"),
        ("0:1.0,1:2.5", "(0, 2]"),
        ("0.2/2.5", "(0, 2]"),
        ("0:1.0,0:0.5", "repeats"),
        ("-1:1.0", ">= 0"),
        ("inf:1.0", "finite"),
        ("0:1:2", "expected"),
        ("0:1,", "expected"),
        ("x:0:1,nan:0.5", "finite"),
        ("x:", "expected"),
        ("1.0/x:abc", "expected"),
    ],
)
def test_bad_text_is_one_line_naming_the_option(text: str, needle: str) -> None:
    with pytest.raises(UsageError) as exc:
        RoadFriction.parse(text, "--mu")
    msg = str(exc.value)
    assert msg.startswith("--mu: ") and needle in msg and "\n" not in msg


# ------------------------------------------------------------------------------------------------- scenario
def test_scenario_builds_road_friction(params: VehicleParams) -> None:
    sc = Scenario.from_options(params, "step-steer", 80.0, mu="0:1.0,3:0.2/1.0")
    assert isinstance(sc.mu, RoadFriction)
    assert sc.mu.min() == 0.2 and sc.mu.split
    assert Scenario.from_options(params, "step-steer", 80.0).mu.at(0.0) == (1.0, 1.0)


@pytest.mark.parametrize("mu", ["3", "0.2/1.0/1.0", "abc", "0:1,0:0.5"])
def test_scenario_rejects_bad_mu(params: VehicleParams, mu: str) -> None:
    with pytest.raises(UsageError, match="^--mu: "):
        Scenario.from_options(params, "step-steer", 80.0, mu=mu)


# ------------------------------------------------------------------------------------------------- sweeps
def test_sweep_mu_axis_takes_split_and_steps() -> None:
    values = ["0.2/1.0", "0:1.0,3:0.3/1.0", "x:0:1.0,50:0.4"]
    spec = parse_spec({"axes": {"mu": [0.9, *values], "maneuver": "step-steer"}}, "<t>")
    assert spec.axis("mu").values == (0.9, *values)  # type: ignore[union-attr]
    assert all(c.params["controller_mu"] is None for c in spec.cases())  # no oracle: the controller estimates it
    lows = sorted(mu_min(c.params["mu"]) for c in spec.cases())
    assert lows == [0.2, 0.3, 0.4, 0.9]  # each road's lowest mu, either side


def test_mu_min() -> None:
    assert mu_min("0.3/1.0") == 0.3
    assert mu_min("1.0/0:1.0,2:0.25") == 0.25
    assert mu_min("x:0:1,10:0.5") == 0.5
    assert mu_min(0.7) == 0.7
    assert math.isfinite(mu_min("1.9"))


@pytest.mark.parametrize(
    ("value", "needle"),
    [("0.2/3.0", "(0, 2]"), ("0.2/abc", "expected"), ("0:1.0,1:0.0", "(0, 2]"), ("1/1/1", "one '/'"),
     ("0:1,0:0.5", "repeats")],
)
def test_sweep_mu_axis_rejects_bad_strings(value: str, needle: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_spec({"axes": {"mu": [1.0, value]}}, "spec.toml")
    msg = str(exc.value)
    assert msg.startswith("spec.toml: key 'axes.mu': ") and repr(value) in msg and needle in msg and "\n" not in msg
