"""Issue 20 items 2 and 4: a control period of plant steps and their trace rows in one compiled call, the trace's
rows handed on in blocks, and the breakdown of a lockstep cycle's time that the link bench reports. Behaviour is
pinned against the step-by-step path it replaced (bit for bit); no timing is asserted."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tvhil.lab.bench import link as bench_link
from sim import plant_kernel as k
from tvhil.lab.link import run_in_process
from sim.plant import Environment, Plant
from sim.scenario import Scenario
from sim.vehicle import TRACE_COLUMNS, _status_row
from tests.netns import require_netns, run_in_netns, tvhil
from tvhil.control.factory import make_controller
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerStatus
from tvhil.telemetry.trace import CsvRowWriter, ParquetRowWriter, Trace


def _reference_rows(params: VehicleParams, man: str, every: int, cycles: int) -> tuple[list[tuple[float, ...]], Trace]:
    """The car's trace the way it was built before issue 20: one kernel call per run of steps up to the next
    recorded one, then :meth:`Plant.record_forces` and the named state views per recorded row; beside it the
    trace :class:`SimulatedVehicle` builds now, with the same commands (a fixed torque split)."""
    sc = Scenario.from_options(params, man, 80.0, duration_s=cycles * 0.01)
    car = sc.vehicle(record_every=every)
    ref = sc.vehicle(record_every=every)
    rows: list[tuple[float, ...]] = []
    status = ControllerStatus(mz_demand_nm=123.0, mu_est=0.9)
    for cyc in range(cycles):
        t_rl, t_rr = 150.0 + cyc, 250.0 - cyc
        for c in (car, ref):
            c.sense()
        car.advance(t_rl, t_rr, status)
        # the reference: the old SimulatedVehicle.advance, spelled out
        plant, st, kk = ref.plant, ref.state, ref._k
        n = min(ref.steps_per_cycle, ref._n_steps - kk)
        ref._update_env(kk * plant.dt_s)
        sws = [ref._steer((kk + j) * plant.dt_s) for j in range(n)]
        deltas = np.array([sw / ref._ratio for sw in sws])
        vx0 = st.vx
        j = 0
        while j < n:
            run = min(every - ((kk + j) % every), n - j)
            plant.run(st, deltas[j:j + run], t_rl, t_rr, ref.env, ref.brakes_nm)
            j += run
            if (kk + j) % every == 0:
                plant.record_forces(st, ref.env, ref.brakes_nm)
                om = st.omega
                if plant.linear:
                    om = tuple(v / params.rolling_radius_m for v in plant.wheel_speeds_mps(st))  # type: ignore[assignment]
                e, b = ref.env, ref.brakes_nm
                rows.append((
                    st.t_s, sws[j - 1], st.delta, st.vx, st.vy, st.r, st.beta_rad, st.x, st.y, st.psi, st.ax, st.ay,
                    ref.torque_sum_nm, t_rl, t_rr, st.t_rl_nm, st.t_rr_nm, st.mz_rear_nm, *st.fz, *st.fx, *st.fy,
                    *st.alpha, e.mu, e.grade_rad, e.wind_mps, *om, *st.kappa, *b, e.mu_left, e.mu_right,
                    ref.distance_m, *_status_row(status),
                ))
        ref._k = kk + n
        ref.distance_m += 0.5 * (vx0 + st.vx) * n * plant.dt_s
        ref.steer_wheel_rad = sws[n - 1]
        ref._steer_rate = (sws[n - 1] - ref._prev_steer) / ref.control_dt_s
        ref._prev_steer = sws[n - 1]
    return rows, car.trace


@pytest.mark.parametrize("every", [1, 3, 7])
@pytest.mark.parametrize("which", ["params", "seed_params"])
def test_car_trace_equals_the_step_by_step_records(which: str, every: int, request: pytest.FixtureRequest) -> None:
    """One compiled call per period (steps and records) gives the rows, bit for bit, that one call per step and
    per record gave: Magic Formula and linear tyres, every row and every 3rd / 7th step (not a divisor of 10)."""
    params = request.getfixturevalue(which)
    rows, trace = _reference_rows(params, "sine-with-dwell", every, 40)
    assert len(rows) == len(trace) == 400 // every
    got = np.array(trace.rows)
    want = np.array(rows)
    assert got.shape == (len(rows), len(TRACE_COLUMNS))
    assert got.tobytes() == want.tobytes()
    assert all(type(x) is float for x in trace.rows[-1])  # plain floats, as before


def test_recorded_run_moves_the_state_as_the_plain_run(params: VehicleParams) -> None:
    """Recording does not touch the state: ``run_recorded`` ends where ``run`` ends, bit for bit."""
    a, b = Plant(params), Plant(params)
    env = Environment(0.8, 0.6, 0.02, 3.0)
    sa, sb = a.initial_state(20.0, env), b.initial_state(20.0, env)
    delta = np.linspace(0.0, 0.05, 10)
    rec = np.zeros((10, k.NREC))
    for _ in range(5):
        a.run(sa, delta, 300.0, 100.0, env, (10.0, 10.0, 0.0, 0.0))
        assert b.run_recorded(sb, delta, 300.0, 100.0, env, (10.0, 10.0, 0.0, 0.0), 0, 2, rec) == 5
    assert sa.xv.tobytes() == sb.xv.tobytes() and sa.hv.tobytes() == sb.hv.tobytes()
    assert sa.fzv.tobytes() == sb.fzv.tobytes()


def test_trace_blocks_equal_rows_one_by_one(tmp_path: Path) -> None:
    """:meth:`Trace.extend` holds and streams what :meth:`Trace.append` of each row does: the same CSV bytes, the
    same Parquet table, the same ring."""
    cols = ["a", "b", "c"]
    block = np.array([[0.1, 1e-300, -2.5], [3.0, math.nan, 7.0], [1 / 3, 2e20, -0.0], [5.0, 6.0, 8.5]])
    one, many = tmp_path / "one.csv", tmp_path / "many.csv"
    t1 = Trace(cols, keep=3, out=CsvRowWriter(one, cols, flush_bytes=10))
    t2 = Trace(cols, keep=3, out=CsvRowWriter(many, cols, flush_bytes=10))
    for row in block.tolist():
        t1.append(tuple(row))
    t2.extend(block[:1])
    t2.extend(block[1:])
    t1.close()
    t2.close()
    assert one.read_bytes() == many.read_bytes()
    assert np.array(t1.rows).tobytes() == np.array(t2.rows).tobytes() and t1.count == t2.count == 4
    whole = Trace(cols)  # every row held: the column arrays come from the blocks, the same numbers
    whole.extend(block[:3])
    whole.extend(block[3:])
    assert all(whole[c].tobytes() == block[:, i].tobytes() for i, c in enumerate(cols))
    whole.append((9.0, 9.5, 10.0))  # a row another way: the arrays come from the rows again
    assert whole["c"].tobytes() == np.append(block[:, 2], 10.0).tobytes()
    pytest.importorskip("pyarrow")
    pq = tmp_path / "t.parquet"
    t3 = Trace(cols, keep=2, out=ParquetRowWriter(pq, cols, group_rows=3))  # blocks straddle row groups
    t3.extend(block[:2])
    t3.extend(block[2:])
    t3.close()
    back = Trace.read(pq)
    assert back.columns == cols and np.array(back.rows).tobytes() == block.tobytes()


def test_in_process_nodes_report_their_cycle_breakdown(params: VehicleParams) -> None:
    """Each node's summary says where its run loop's time went, per cycle (us): parts that add up to the cycle,
    the car's plant and codec and the controller's control step measured, not estimated."""
    sc = Scenario.from_options(params, "sine-with-dwell", 80.0, duration_s=0.3)
    link = run_in_process(sc, make_controller("lqr", params, mu=1.0))
    car = link.vehicle.summary()["cycle_breakdown_us"]
    ctl = link.controller.summary()["cycle_breakdown_us"]
    assert set(car) == {"sense", "codec", "transport", "plant", "telemetry", "wait", "other", "cycle"}
    assert set(ctl) == {"control", "codec", "transport", "wait", "other", "cycle"}
    assert car["wait"] is None and ctl["wait"] is None  # the virtual bus cannot tell waiting from work
    for b in (car, ctl):
        parts = [v for key, v in b.items() if key != "cycle" and v is not None]
        assert math.isclose(sum(parts), b["cycle"], rel_tol=1e-9)
    assert car["plant"] > 0 and car["codec"] > 0 and car["sense"] > 0 and ctl["control"] > 0 and ctl["codec"] > 0


@pytest.mark.netns
def test_two_process_lockstep_reports_the_breakdown() -> None:
    """The link bench's two-process figures carry ``breakdown_us``: the car's parts and its wait for the answer,
    the controller's busy parts, the rest of the wait as bus and scheduling."""
    require_netns()
    lock = bench_link.lockstep_two_processes(0.3, 1)
    b = lock["breakdown_us"]
    assert set(b) == {"cycle", "car", "controller", "controller_busy", "bus_and_scheduling"}
    assert b["car"]["wait"] > 0 and b["car"]["plant"] > 0 and b["controller"]["control"] > 0
    assert math.isclose(sum(b["car"].values()), b["cycle"], rel_tol=1e-9)
    assert math.isclose(b["bus_and_scheduling"], b["car"]["wait"] - b["controller_busy"], rel_tol=1e-9)


@pytest.mark.netns
def test_two_process_demo_reads_a_parquet_trace(tmp_path: Path) -> None:
    """``tvhil demo --out x.parquet`` over two processes reads the car's Parquet trace back for its KPIs (it read
    every trace as CSV); without ``--out`` the car streams its trace as Parquet too, where pyarrow is installed."""
    require_netns()
    pytest.importorskip("pyarrow")
    out, summary = tmp_path / "two.parquet", tmp_path / "s.json"
    proc = run_in_netns(tvhil("demo", "step-steer", "--duration", "0.5", "--controller", "off", "--interface",
                              "udp_multicast", "--channel", "239.74.0.7", "--out", str(out), "--summary-json",
                              str(summary)))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(summary.read_text())["kpis"] is not None and len(Trace.read(out)) == 500
