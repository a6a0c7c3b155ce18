"""Rerun telemetry: the --rerun option, a recording read back entity by entity against the run's own time series
(live link and batch), one recording from two processes, the non-blocking queue (absent viewer, full queue), the
replay time line, and the default blueprint."""

from __future__ import annotations

import socket
from collections.abc import Mapping
import time
from pathlib import Path

import numpy as np
import pytest

from tvhil.lab.link import run_in_process
from sim.scenario import Scenario
from tvhil.lab.batch import simulate
from sim.vehicle import TRUTH_COLUMNS
from sim.vehicle_telemetry import TRUTH_GROUPS, log_trace
from tvhil.telemetry import blueprint as tm
from tvhil.cli import main
from tvhil.control.factory import make_controller
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.sink import NullSink, RestampSink, SceneSink
from tvhil.telemetry.recording import read_rrd
from tvhil.telemetry.rerun_sink import RerunSink
from tvhil.telemetry.target import RerunTarget, parse_rerun_target
from tvhil.telemetry.wire import may_raise_priority_to

#: every entity the default blueprint plots (its contents) plus the top-down view's
BLUEPRINT_ENTITIES = sorted(set(
    tm.YAW_PLOT + tm.TORQUE_PLOT + tm.BOUNDS_PLOT + tm.BETA_PLOT + tm.VY_PLOT + tm.MU_PLOT + tm.MZ_PLOT + tm.SOLVER_PLOT
    + tm.TIMING_PLOT + tm.STEER_PLOT + tm.VX_PLOT + tm.TSUM_PLOT + tm.CAN_PLOT + tm.CAN_ERR_PLOT + tm.TYRE_FZ_PLOT
    + tm.TYRE_ALPHA_PLOT + tm.TYRE_KAPPA_PLOT
))
TOPDOWN = ["vehicle/topdown/body", "vehicle/topdown/forces", "vehicle/topdown/path"]


def free_port() -> int:
    """A local port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------------------------ the option
@pytest.mark.parametrize("text, mode, host, port, path", [
    ("off", "off", "127.0.0.1", 9876, None),
    ("spawn", "spawn", "127.0.0.1", 9876, None),
    ("spawn=9999", "spawn", "127.0.0.1", 9999, None),
    ("connect", "connect", "127.0.0.1", 9876, None),
    ("connect=9000", "connect", "127.0.0.1", 9000, None),
    ("connect=localhost:9100", "connect", "localhost", 9100, None),
    ("connect=rerun+http://127.0.0.1:9200/proxy", "connect", "127.0.0.1", 9200, None),
    ("save=out/run.rrd", "save", "127.0.0.1", 9876, Path("out/run.rrd")),
])
def test_parse_rerun_target(text: str, mode: str, host: str, port: int, path: Path | None) -> None:
    t = parse_rerun_target(text)
    assert (t.mode, t.host, t.port, t.path) == (mode, host, port, path)
    assert parse_rerun_target(str(t)) == t


@pytest.mark.parametrize("bad", ["save", "save=run.csv", "view", "spawn=x", "connect=host:70000", "off=1"])
def test_bad_rerun_option_is_one_line_exit_2(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError):
        parse_rerun_target(bad)
    assert main(["demo", "--rerun", bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rerun" in err[0]


@pytest.mark.parametrize("rid", ["", "   "])
def test_an_empty_recording_id_is_one_line_exit_2(rid: str, capsys: pytest.CaptureFixture[str]) -> None:
    """An empty id became a fresh UUID in silence: the processes of one run would not have shared it."""
    assert main(["simulate", "step-steer", "--duration", "0.1", "--rerun", "off", "--recording-id", rid]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--recording-id" in err[0] and "empty id" in err[0]


def test_null_sink_is_a_scene_sink_and_restamp_forwards() -> None:
    assert isinstance(NullSink(), SceneSink)
    got: list[tuple[str, float, dict[str, float]]] = []

    class Rec:
        def scalars(self, entity: str, t_s: float, values: dict[str, float]) -> None:
            got.append((entity, t_s, dict(values)))

        def close(self) -> None:
            raise AssertionError("RestampSink must not close the sink it forwards to")

    s = RestampSink(Rec(), lambda: 1.25)
    s.scalars("tvc", 99.0, {"a": 1.0})
    s.close()
    assert got == [("tvc", 1.25, {"a": 1.0})]


# ------------------------------------------------------------------------------------------ live recording
@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory, params: VehicleParams):  # type: ignore[no-untyped-def]
    """A 1.5 s double lane change over the in-process CAN link with the LQR, saved to an .rrd. Ideal sensors: the
    test compares what the controller logged with the car's truth, so only the DBC's resolution may differ."""
    from dataclasses import replace

    from tvhil.config.sensors import SensorParams

    params = replace(params, sensors=SensorParams.ideal())
    path = tmp_path_factory.mktemp("rrd") / "live.rrd"
    sc = Scenario.from_options(params, "double-lane-change", 80.0, duration_s=1.5)
    sink = RerunSink(RerunTarget("save", path=path), recording_id="tvhil-test-live")
    link = run_in_process(sc, make_controller("lqr", params, mu=1.0), sink=sink)
    sink.close()
    return link, sink, read_rrd(path)


def test_live_recording_has_every_entity_with_the_runs_values(live) -> None:  # type: ignore[no-untyped-def]
    link, sink, rrd = live
    assert sink.stats.dropped == 0 and not sink.stats.errors
    assert rrd.application_ids == ["tvhil"] and rrd.recording_ids == ["tvhil-test-live"]
    assert rrd.blueprints == 1
    ent = rrd.entities
    missing = [e for e in BLUEPRINT_ENTITIES + TOPDOWN + ["vehicle/topdown/cones"] if e not in ent]
    assert not missing, missing
    tr = link.car.trace
    cycles = link.vehicle.report.cycles
    assert cycles == 150 and len(tr) == 1500
    end_rows = slice(9, None, 10)  # the trace's row at the end of each 10 ms cycle
    for group, cols in TRUTH_GROUPS:
        for name, i in cols:
            e = ent[f"{group}/{name}"]
            col = TRUTH_COLUMNS[i]
            assert e.rows == cycles, (group, name, e.rows)
            assert np.array_equal(e.times["sim_time"], np.round(tr["t_s"][end_rows] * 1e9) * 1e-9)
            assert e.scalars is not None and np.array_equal(e.scalars, tr[col][end_rows]), (group, name)
    # the controller: one row per cycle it ran (the car's arming cycle included), on the car's simulated time
    c = link.controller.report.cycles
    for name in ("r_ref_rps", "beta_est_rad", "t_rl_cmd_nm", "t_rr_max_nm", "solver_iterations", "mode"):
        assert ent[f"tvc/{name}"].rows == c
    t_tvc = ent["tvc/yaw_rate_rps"].times["sim_time"]
    assert t_tvc[0] == 0.0 and abs(t_tvc[-1] - (cycles - 1) * 0.01) < 1e-9
    # the controller's measured yaw rate is the car's truth at the cycle start, through the DBC's resolution
    r_meas = ent["tvc/yaw_rate_rps"].scalars
    assert r_meas is not None
    truth = np.interp(t_tvc[-cycles:], tr["t_s"], tr["r_rps"])
    assert np.max(np.abs(r_meas[-cycles:] - truth)) < 2e-3
    # the commands the controller logged are those the motors got (to the DBC's 0.1 N m)
    cmd = ent["tvc/t_rl_cmd_nm"].scalars
    assert cmd is not None and np.max(np.abs(cmd[-cycles:] - tr["t_rl_cmd_nm"][end_rows])) <= 0.051
    # CAN: a latency per answered cycle, counters every 10 cycles
    lat = ent["can/latency_us"]
    assert lat.rows == len(link.vehicle.report.latency_s) == cycles
    hist = link.vehicle.report.latency_s  # bounded: the logged samples are the histogram's, to its resolution
    assert lat.scalars is not None and lat.scalars[-1] == hist.last * 1e6 and lat.scalars.max() == hist.max * 1e6
    assert abs(hist.quantile(0.99) * 1e6 / np.percentile(lat.scalars, 99, method="inverted_cdf") - 1) <= 0.01
    assert ent["can/rate/VEH_IMU"].rows == cycles // 10
    assert ent["can/rate/VEH_IMU"].scalars is not None and np.allclose(ent["can/rate/VEH_IMU"].scalars[1:], 100.0)
    e2e = ent["can/counters/e2e_errors"].scalars
    assert e2e is not None and len(e2e) == cycles // 10 and not e2e.any()
    # top-down: the car (outline + 4 wheels) and 4 force arrows each cycle, the path every 10 cycles
    assert ent["vehicle/topdown/body"].rows == cycles and ent["vehicle/topdown/forces"].rows == cycles
    assert ent["vehicle/topdown/path"].rows == cycles // 10
    assert ent["vehicle/topdown/cones"].static


# ------------------------------------------------------------------------------------------ batch recording
def test_batch_recording_is_the_whole_trace(tmp_path: Path, params: VehicleParams) -> None:
    res = simulate(params, "sine-with-dwell", 80 / 3.6, make_controller("lqr", params, mu=1.0))
    path = tmp_path / "batch.rrd"
    sink = RerunSink(RerunTarget("save", path=path), max_queue=None, blueprint=tm.default_blueprint(window_s=None))
    log_trace(sink, res.trace, res.maneuver, params)
    sink.close()
    rrd = read_rrd(path)
    tr = res.trace
    n = len(tr)
    assert n == 5000
    for name, col in (("state/r_rps", "r_rps"), ("state/beta_rad", "beta_rad"), ("motor/t_rr_nm", "t_rr_nm"),
                      ("wheel/rl/fz_n", "fz_rl_n"), ("wheel/fr/alpha_rad", "alpha_fr_rad"),
                      ("driver/steer_wheel_rad", "steer_wheel_rad")):
        e = rrd.entities[f"vehicle/{name}"]
        assert e.rows == n
        assert e.scalars is not None and np.array_equal(e.scalars, tr[col])
    beta_est = rrd.entities["tvc/beta_est_rad"]
    assert beta_est.rows == n // 10
    assert beta_est.scalars is not None and np.array_equal(beta_est.scalars, tr["beta_est_rad"][::10])
    assert np.allclose(beta_est.times["sim_time"], np.arange(n // 10) * 0.01)
    assert rrd.entities["tvc/solve_time_us"].scalars is not None
    assert rrd.entities["vehicle/topdown/body"].rows == n // 40  # 25 Hz


# ------------------------------------------------------------------------------------------ never blocking
def test_absent_viewer_never_stops_the_loop(params: VehicleParams) -> None:
    """Connect to a port where nothing listens: the loop runs as without telemetry, everything is counted as
    dropped, and closing does not wait for the viewer."""
    sc = Scenario.from_options(params, "step-steer", 80.0, duration_s=1.0)
    t0 = time.perf_counter()
    run_in_process(sc, make_controller("off", params))
    plain = time.perf_counter() - t0
    sink = RerunSink(RerunTarget("connect", port=free_port()))
    t0 = time.perf_counter()
    link = run_in_process(sc, make_controller("off", params), sink=sink)
    run_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    sink.close()
    close_s = time.perf_counter() - t0
    assert link.vehicle.report.cycles == 100 and link.vehicle.report.misses == 0
    s = sink.summary()
    assert s["viewer_reachable"] is False and s["rows_sent"] == 0
    assert s["dropped"] == s["accepted"] > 1000 and s["dropped_viewer_unreachable"] == s["dropped"]
    assert run_s < plain + 2.0 and close_s < 2.0
    assert "dropped" in sink.summary_line()


def test_full_queue_drops_and_counts() -> None:
    """A thread that cannot keep up: items past ``max_queue`` are dropped (counted), the caller never waits."""
    sink = RerunSink(RerunTarget("connect", port=free_port()), max_queue=50, flush_interval_s=30.0)
    t0 = time.perf_counter()
    for k in range(1000):
        sink.scalars("tvc", k * 0.01, {"x": float(k)})
    per_call = (time.perf_counter() - t0) / 1000
    assert sink.stats.dropped_queue_full == 950 and sink.stats.accepted == 50
    assert per_call < 50e-6
    sink.close()
    assert sink.stats.dropped == 1000  # the 50 queued ones could not reach a viewer either
    sink.scalars("tvc", 0.0, {"x": 1.0})
    assert sink.stats.dropped_after_close == 1


def test_replay_time_line(tmp_path: Path) -> None:
    """A replay logs ``replay/...`` at a CAN log's time stamps (s since the epoch): time line ``log_time``."""
    path = tmp_path / "replay.rrd"
    sink = RerunSink(RerunTarget("save", path=path), timeline="log_time", time_kind="auto", blueprint=False)
    t0 = 1_700_000_000.0
    for k in range(20):
        sink.scalars("replay/tvc", t0 + 0.01 * k, {"mz_demand_nm": float(k), "bad": float("nan")})
    sink.close()
    rrd = read_rrd(path)
    e = rrd.entities["replay/tvc/mz_demand_nm"]
    assert e.rows == 20 and rrd.blueprints == 0
    assert np.allclose(e.times["log_time"], t0 + 0.01 * np.arange(20), atol=1e-6, rtol=0)
    assert e.scalars is not None and np.array_equal(e.scalars, np.arange(20.0))
    bad = rrd.entities["replay/tvc/bad"].scalars
    assert bad is not None and np.isnan(bad).all()  # non-finite values are sent as nulls
    assert sink.stats.rows_sent == 20


# ------------------------------------------------------------------------------------------ CLI plumbing
def test_demo_with_rerun_save(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "demo.rrd"
    assert main(["demo", "step-steer", "--duration", "1", "--controller", "lqr", "--rerun", f"save={path}",
                 "--recording-id", "demo-1"]) == 0
    out = capsys.readouterr().out
    assert "telemetry (car): rerun save=" in out and "0 dropped" in out
    rrd = read_rrd(path)
    assert rrd.recording_ids == ["demo-1"]
    assert rrd.entities["vehicle/state/r_rps"].rows == 100 and rrd.entities["tvc/r_ref_rps"].rows >= 100


def test_simulate_with_rerun_save(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "sim.rrd"
    assert main(["simulate", "step-steer", "--duration", "1", "--rerun", f"save={path}"]) == 0
    assert "telemetry: rerun save=" in capsys.readouterr().out
    assert read_rrd(path).entities["vehicle/state/vx_mps"].rows == 1000


def test_two_processes_one_recording(tmp_path: Path) -> None:
    """``tvhil demo`` over udp_multicast (two OS processes, private network namespace): each child saves its own
    recording with the same id, merged into one file that holds the car's truth and the controller's signals."""
    from tests.netns import require_netns, run_in_netns, tvhil

    require_netns()
    path = tmp_path / "two.rrd"
    proc = run_in_netns(tvhil("demo", "step-steer", "--duration", "1", "--interface", "udp_multicast",
                              "--channel", "239.74.0.6", "--rerun", f"save={path}", "--recording-id", "two-1"))
    assert proc.returncode == 0, proc.stderr
    assert "both processes' recordings merged" in proc.stdout
    rrd = read_rrd(path)
    assert rrd.recording_ids == ["two-1"] and rrd.application_ids == ["tvhil"]
    assert rrd.entities["vehicle/state/r_rps"].rows == 100
    assert rrd.entities["tvc/r_ref_rps"].rows >= 100
    assert rrd.entities["can/latency_us"].rows == 100


def test_default_blueprint_builds() -> None:
    import rerun.blueprint as rrb

    assert isinstance(tm.default_blueprint(), rrb.Blueprint)
    assert isinstance(tm.default_blueprint(window_s=None), rrb.Blueprint)


def test_killed_viewer_never_stops_the_loop(params: VehicleParams) -> None:
    """A headless viewer spawned here takes the stream, then is killed at cycle 100 of a lockstep run (the run
    waits, bounded, until the logging process has seen the viewer go): the loop runs to its end with no inverter
    fallback, what could not be sent after the kill is counted as dropped, and closing returns. No wall-clock
    figure: the kill happens at a cycle, not at a time, so the machine's load cannot change the outcome."""
    import subprocess

    from tvhil.telemetry.viewer import spawn_viewer

    port = free_port()
    started: list[subprocess.Popen[bytes]] = []
    if not spawn_viewer(port, headless=True, started=started):
        for p in started:
            p.kill()
        pytest.skip("the headless viewer could not be started here")

    class KillViewerAt(RerunSink):
        """At the car's 100th cycle: waits until the viewer has taken rows, kills it, then waits until the logging
        process reports it gone."""

        calls = 0
        seen_gone = False

        def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
            super().scalars(entity, t_s, values)
            if entity == "vehicle/state":  # once per car cycle
                KillViewerAt.calls += 1
                if KillViewerAt.calls == 100:
                    t_end = time.monotonic() + 20.0  # first the viewer has taken some of the stream
                    while time.monotonic() < t_end and self.stats.rows_sent == 0:
                        time.sleep(0.05)
                    for p in started:
                        p.kill()
                        p.wait(timeout=10)
                    t_end = time.monotonic() + 20.0
                    while time.monotonic() < t_end and self.stats.viewer_reachable is not False:
                        super().scalars("probe", t_s, {"x": 0.0})  # traffic the logging process must try to send
                        time.sleep(0.05)
                    KillViewerAt.seen_gone = self.stats.viewer_reachable is False

    try:
        sink = KillViewerAt(RerunTarget("connect", port=port), probe_interval_s=0.2, flush_interval_s=0.05)
        sc = Scenario.from_options(params, "step-steer", 80.0, duration_s=3.0)
        link = run_in_process(sc, make_controller("off", params), sink=sink, lockstep=True)
        rep = link.vehicle.report
        assert KillViewerAt.calls >= 100 and KillViewerAt.seen_gone
        assert rep.cycles == 300 and rep.misses == 0 and rep.fallback_cycles == 0  # the loop ran to its end
        t0 = time.perf_counter()
        sink.close()
        assert time.perf_counter() - t0 < 12.0  # close_timeout_s bounds it (10 s by default)
        s = sink.summary()
        assert s["rows_sent"] > 0 and s["dropped_viewer_unreachable"] > 0 and s["viewer_reachable"] is False
    finally:
        for p in started:
            p.kill()
            p.wait(timeout=10)


# ------------------------------------------------------------------------------------------ the logging process
def _gone(pid: int) -> bool:
    """The process ``pid`` has exited (a zombie nobody reaps counts as exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def _wait_gone(pid: int, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if _gone(pid):
            return True
        time.sleep(0.05)
    return _gone(pid)


def test_rerun_runs_in_a_logging_process_only() -> None:
    """The caller's process never imports Rerun (nor pyarrow): a fresh interpreter saves a recording and lists its
    modules after closing."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "only.rrd"
        code = ("import sys; from pathlib import Path; from tvhil.telemetry.rerun_sink import RerunSink, RerunTarget; "
                "s = RerunSink(RerunTarget('save', path=Path(sys.argv[1]))); s.scalars('tvc', 0.0, {'x': 1.0}); "
                "s.close(); print(sorted(m for m in sys.modules if m.split('.')[0] in "
                "('rerun', 'rerun_bindings', 'pyarrow'))); print(s.stats.rows_sent, s.stats.errors)")
        proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.splitlines() == ["[]", "1 []"]
        assert read_rrd(path).entities["tvc/x"].rows == 1


def test_logging_process_is_nicer_in_its_own_process_group_and_exits_on_close(tmp_path: Path) -> None:
    import os

    sink = RerunSink(RerunTarget("save", path=tmp_path / "p.rrd"))
    pid = sink.logger_pid
    assert pid is not None and pid != os.getpid() and sink.stats.logger_ready_s is not None
    assert os.getpgid(pid) != os.getpgid(0)  # a Ctrl-C on the terminal does not reach it
    assert os.getsid(pid) == os.getsid(0)  # same session: its niceness counts against the loop (autogroup)
    own = os.getpriority(os.PRIO_PROCESS, 0)
    assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, own + 10)
    # the loop wins the CPU at once; SCHED_IDLE only where the owner may undo it at the close (root, RLIMIT_NICE)
    assert os.sched_getscheduler(pid) == (os.SCHED_IDLE if may_raise_priority_to(own) else os.SCHED_OTHER)
    sink.scalars("tvc", 0.0, {"x": 1.0})
    sink.close()
    assert _gone(pid)
    assert sink.stats.rows_sent == 1 and sink.stats.logger_received == sink.stats.handed_off == 1


N_BUSY = 20_000


def test_close_completes_the_recording_on_a_machine_other_work_keeps_busy(tmp_path: Path) -> None:
    """Other processes keep every CPU busy (as a sweep beside a run does): under SCHED_IDLE the logging process got
    no CPU, never read the end of the data to raise its own priority, and the close timed out and killed it with
    nothing of the run written (seen in CI: ``dropped_logger_lost`` 1591 of 1847). The close now gives it the
    owner's priority first: the recording is complete, well inside the close timeout."""
    import os
    import subprocess
    import sys

    if not hasattr(os, "SCHED_IDLE"):
        pytest.skip("no SCHED_IDLE here")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range((os.cpu_count() or 1) + 1)]
    try:
        sink = RerunSink(RerunTarget("save", path=tmp_path / "busy.rrd"), recording_id="busy", close_timeout_s=10.0)
        pid = sink.logger_pid
        idle = may_raise_priority_to(os.getpriority(os.PRIO_PROCESS, 0))
        assert pid is not None and os.sched_getscheduler(pid) == (os.SCHED_IDLE if idle else os.SCHED_OTHER)
        for k in range(N_BUSY):
            sink.scalars("tvc", k * 0.01, {"x": float(k), "y": -float(k)})
        sink.close()
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    s = sink.summary()
    assert s["dropped"] == 0 and not s["errors"], s
    assert _gone(pid)
    e = read_rrd(tmp_path / "busy.rrd").entities["tvc/x"]
    assert e.rows == N_BUSY and e.scalars is not None and np.array_equal(e.scalars, np.arange(float(N_BUSY)))


def test_owner_killed_leaves_no_orphan_and_a_complete_file(tmp_path: Path) -> None:
    """SIGKILL the sink's owner: its logging process sees the pipe close, writes what it was given and exits."""
    import subprocess
    import sys

    path = tmp_path / "killed.rrd"
    code = (
        "import os, signal, sys, time; from pathlib import Path; from tvhil.telemetry.rerun_sink import RerunSink, RerunTarget\n"
        "s = RerunSink(RerunTarget('save', path=Path(sys.argv[1])), recording_id='killed', flush_interval_s=0.05)\n"
        "for k in range(500): s.scalars('tvc', k * 0.01, {'x': float(k)})\n"
        "t_end = time.monotonic() + 30\n"
        "while s.stats.handed_off < 500 and time.monotonic() < t_end: time.sleep(0.01)\n"
        "print(s.logger_pid, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    pid = int(proc.stdout.split()[0])
    assert _wait_gone(pid, 20.0), "the logging process outlived its owner"
    rrd = read_rrd(path)
    assert rrd.recording_ids == ["killed"]
    e = rrd.entities["tvc/x"]
    assert e.rows == 500 and e.scalars is not None and np.array_equal(e.scalars, np.arange(500.0))


def test_close_is_bounded_when_the_logging_process_hangs(tmp_path: Path) -> None:
    """A logging process that stops answering (SIGSTOP) is killed at the close timeout; what it was handed is
    counted as lost."""
    import os
    import signal

    sink = RerunSink(RerunTarget("save", path=tmp_path / "hang.rrd"), close_timeout_s=2.0)
    pid = sink.logger_pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    for k in range(100):
        sink.scalars("tvc", k * 0.01, {"x": float(k)})
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 6.0
    assert _wait_gone(pid, 5.0)
    s = sink.summary()
    assert s["dropped_logger_lost"] == 100 and s["dropped"] == 100
    assert any("killed" in e for e in s["errors"])


def test_dead_logging_process_never_stops_the_caller() -> None:
    """The logging process dies mid-run: the caller's calls still return at once, everything after is counted as
    lost, and closing returns."""
    import os
    import signal

    sink = RerunSink(RerunTarget("connect", port=free_port()), flush_interval_s=0.05)
    pid = sink.logger_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    t0 = time.perf_counter()
    for k in range(2000):
        sink.scalars("tvc", k * 0.01, {"x": float(k)})
        if k % 100 == 0:
            time.sleep(0.01)
    assert (time.perf_counter() - t0) < 2.0
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 2.0
    s = sink.summary()
    assert s["accepted"] == 2000 and s["dropped_logger_lost"] == 2000 and s["rows_sent"] == 0
    assert any("logging process" in e for e in s["errors"])


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_signal_mid_run_leaves_a_complete_recording(tmp_path: Path, sig: str) -> None:
    """``tvhil demo --realtime --rerun save=...`` stopped by SIGINT to its whole process group (a Ctrl-C) or by
    SIGTERM: the demo closes the sink, the recording holds every cycle the car ran, no logging process is left
    behind, and the exit status says which signal stopped it."""
    import json
    import os
    import signal
    import subprocess
    import sys

    path = tmp_path / "sig.rrd"
    summary = tmp_path / "sig.json"
    proc = subprocess.Popen([sys.executable, "-m", "tvhil.cli", "demo", "step-steer", "--duration", "20", "--realtime",
                             "--rerun", f"save={path}", "--recording-id", "sig-1", "--summary-json", str(summary)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t_end = time.monotonic() + 60  # a bound for a broken run, not a pass condition
        while not path.exists() and time.monotonic() < t_end and proc.poll() is None:
            time.sleep(0.05)  # the logging process has opened the file (the blueprint, about 130 kB)
        opened = path.stat().st_size if path.exists() else 0
        # mid-run: the recording has grown by 400 kB (about 0.6 s of cycles, 60 of them), however long the
        # start-up took (kernels compiling in a fresh checkout), instead of a fixed 2 s after the file appeared
        while path.exists() and path.stat().st_size < opened + 400_000 and time.monotonic() < t_end \
                and proc.poll() is None:
            time.sleep(0.05)
        if sig == "SIGINT":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + getattr(signal, sig), err  # 130 / 143, as for the two-process demo
    vs = json.loads(summary.read_text())["vehicle"]
    tel = vs["telemetry"]
    assert 20 < vs["cycles"] < 2000 and tel["dropped"] == 0 and not tel["errors"]
    assert _gone(tel["logger_pid"])
    rrd = read_rrd(path)
    assert rrd.recording_ids == ["sig-1"]
    assert rrd.entities["vehicle/state/r_rps"].rows == vs["cycles"]
    assert rrd.entities["can/latency_us"].rows == vs["latency"]["n"]
    assert rrd.entities["tvc/r_ref_rps"].rows >= vs["cycles"] - 1
