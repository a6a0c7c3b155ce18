"""Sensor offsets learned online and the yaw-rate feedback's deadband (issue 17, item 6): the gyro's bias at
standstill and on straight driving, the steering offset once the gyro is calibrated, and a feedback that engages
with hysteresis and moves the command without a step; in closed loop, sensor errors on a straight road make no yaw
moment."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvhil.control.config import load_controller_config
from tvhil.control.engagement import EngagementConfig, FeedbackEngagement
from tvhil.control.offsets import OffsetConfig, SensorOffsets
from tvhil.config.vehicle import VehicleParams

DEG = math.pi / 180.0
DT = 0.01


def _offsets(params: VehicleParams) -> SensorOffsets:
    return SensorOffsets(params, DT)


def test_standstill_learns_the_gyro_bias_then_straight_driving_the_steering_offset(params: VehicleParams) -> None:
    """A gyro reading 0.3 deg/s and a steering sensor reading 1.5 deg on a car that stands, then drives straight
    (true yaw rate 0, true steering 0): 5 standstill time constants learn the bias to 1 % (e^-5 = 0.7 %); the
    straight drive then attributes the rest to the steering sensor, whose offset after 5 of its time constants (100
    s) is within 2 % of 1.5 deg, and both corrected readings are zero."""
    est = _offsets(params)
    bias, sw_off = 0.3 * DEG, 1.5 * DEG
    cfg = OffsetConfig()
    for _ in range(int(5 * cfg.standstill_tau_s / DT)):
        est.step(0.0, (0.0,) * 4, sw_off, 0.0, bias, 0.0)
    assert est.calibrated_at_standstill and est.state == "standstill"
    assert est.yaw_rate_bias_rps == pytest.approx(bias, rel=0.01)
    v = 20.0
    for _ in range(int((cfg.straight_settle_s + 5 * cfg.steer_tau_s) / DT)):
        r, sw = est.step(v, (v,) * 4, sw_off, 0.0, bias, 0.0)
    assert est.state == "straight: steering offset"
    assert est.steer_offset_rad == pytest.approx(sw_off, rel=0.02)
    assert abs(r) < 0.01 * DEG and abs(sw) < 0.03 * DEG


def test_without_a_standstill_the_straight_residual_is_the_gyros(params: VehicleParams) -> None:
    """No standstill: on a straight drive the yaw-rate residual is taken as the gyro's bias (a car cannot tell the
    two apart there), so the corrected yaw rate still goes to the steering's steady state; bounded at 2 deg/s."""
    est = _offsets(params)
    v = 25.0
    for _ in range(int(60.0 / DT)):
        r, _sw = est.step(v, (v,) * 4, 0.0, 0.0, 0.4 * DEG, 0.0)
    assert not est.calibrated_at_standstill
    assert est.yaw_rate_bias_rps == pytest.approx(0.4 * DEG, rel=0.01)
    for _ in range(int(200.0 / DT)):
        est.step(v, (v,) * 4, 0.0, 0.0, 5.0 * DEG, 0.0)
    assert est.yaw_rate_bias_rps == pytest.approx(OffsetConfig().yaw_rate_bias_max_rps)


def test_turning_or_slow_driving_learns_nothing(params: VehicleParams) -> None:
    """Steering 20 deg at 20 m/s, or driving at 5 m/s: neither standstill nor straight driving, the offsets stay."""
    est = _offsets(params)
    for _ in range(2000):
        est.step(20.0, (20.0,) * 4, 20.0 * DEG, 0.0, 5.0 * DEG, 3.0)
        est.step(5.0, (5.0,) * 4, 0.0, 0.0, 1.0 * DEG, 0.0)
    assert est.yaw_rate_bias_rps == 0.0 and est.steer_offset_rad == 0.0 and est.state == "idle"


def _engagement() -> FeedbackEngagement:
    return FeedbackEngagement(load_controller_config().activation.feedback, DT)


def test_feedback_engages_with_hysteresis_and_ramps() -> None:
    """Released below the deadband; engaged above 1 deg/s of error (or 2 deg/s of reference); released only after
    0.5 s below the off thresholds; the weight moves by at most dt / ramp_s a cycle (no step in the command)."""
    cfg: EngagementConfig = load_controller_config().activation.feedback
    e = _engagement()
    weights = []
    for err in [0.8] * 50 + [1.2] * 50 + [0.7] * 100 + [0.3] * 100:
        weights.append(e.step(err * DEG, 0.0, False))
    w = np.array(weights)
    assert np.all(w[:50] == 0.0)              # inside the deadband
    assert w[99] == 1.0                       # engaged, ramped up
    assert np.all(w[100:200] == 1.0)          # 0.7 deg/s: above the off threshold, stays engaged
    i_release = 200 + int(round(cfg.release_s / DT))
    assert np.all(w[200:i_release - 1] == 1.0) and w[-1] == 0.0
    assert np.max(np.abs(np.diff(w))) <= DT / cfg.ramp_s + 1e-12
    e.reset()
    assert e.step(0.0, 3.0 * DEG, False) > 0.0 and e.engaged    # the driver turning engages it
    e.reset()
    assert e.step(0.0, 0.0, True) > 0.0                         # so does the sideslip limiter


def test_integrator_bleeds_while_released() -> None:
    e = _engagement()
    q = 1.0
    for _ in range(500):
        e.step(0.0, 0.0, False)
        q = e.leak(q)
    assert q < math.exp(-4.0)  # 5 s against the 1 s leak time constant


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
def test_straight_driving_with_sensor_errors_makes_no_yaw_moment(params: VehicleParams, controller: str) -> None:
    """The simulated car drives straight at 80 km/h for 20 s with the production sensor errors (gyro bias 0.3 deg/s,
    steering offset 1 deg, noise, quantisation, delay; sim/MODEL.md): the LQR's yaw-moment demand stays below 150 N m
    and its median under 50 N m (without the deadband the feed-forward of the unlearned 1 deg steering offset alone
    was 38 N m throughout), and the heading changes by less than 0.2 deg (the passive car's: 0.0).
    Noise bursts may engage the feedback for a moment; the hysteresis and the ramp keep it short and small."""
    from tvhil.lab.batch import simulate
    from sim.maneuvers import constant
    from tvhil.control.factory import make_controller

    v = 80 / 3.6
    res = simulate(params, constant(params, v, amplitude_deg=0.0, duration_s=20.0), v,
                   make_controller(controller, params, mu=1.0), record_every=10)
    tr = res.trace
    mz = np.abs(tr["mz_achieved_nm"][tr["t_s"] > 0.5])
    assert np.max(mz) < 150.0 and np.median(mz) < 50.0
    assert abs(math.degrees(tr["psi_rad"][-1])) < 0.2
