"""The car's trace over long runs (issue 19 item 2): ``tvhil sim`` holds a bounded ring of rows whatever the run's
length and streams every row to ``--out`` as it goes; the streamed CSV is byte for byte what the in-memory writer
writes of the same run. Lockstep on python-can's virtual bus in this process (no sleeps, no timing)."""

from __future__ import annotations

import csv
import itertools
import signal
import threading
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pytest

from tvhil.lab.link import run_in_process
from sim.scenario import Scenario
from sim.vehicle import LIVE_TRACE_ROWS, TRACE_COLUMNS, SimulatedVehicle, live_trace
from tvhil.node.clock import LogicalClock
from tvhil.cli import main
from tvhil.can.codec import Codec
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.trace import CsvRowWriter, ParquetRowWriter, Trace
from tvhil.errors import UsageError
from tvhil.can.transport import BusConfig, open_bus

from tests.doubles import FixedMz

_channels = itertools.count()


def _old_writer(path: Path, columns: Sequence[str], rows: Sequence[Sequence[float]]) -> None:
    """The in-memory trace writer before streaming (``tvhil.trace.write_csv`` until issue 19): the format to keep."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        w.writerows(rows)


@pytest.fixture
def restore_signals() -> Iterator[None]:
    """``tvhil sim`` installs SIGINT/SIGTERM handlers in this (the main) thread: put pytest's back."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _sim_cli(params: VehicleParams, argv: list[str], monkeypatch: pytest.MonkeyPatch) -> tuple[int, SimulatedVehicle]:
    """``tvhil sim ARGV`` in lockstep on a private virtual bus, a controller node (FixedMz 800 N m) in a thread;
    returns the exit status and the car it ran."""
    channel = f"trace-stream-{next(_channels)}"
    cars: list[SimulatedVehicle] = []
    real_vehicle = Scenario.vehicle

    def spy(self: Scenario, *a: Any, **k: Any) -> SimulatedVehicle:
        car = real_vehicle(self, *a, **k)
        cars.append(car)
        return car

    monkeypatch.setattr(Scenario, "vehicle", spy)
    port = open_bus(BusConfig("virtual", channel))
    node = ControllerNode(port, Codec(), FixedMz(params, 800.0), params, LogicalClock(),
                          config=NodeConfig(period_s=0.01, lockstep=True))
    done = threading.Event()
    th = threading.Thread(target=node.run, args=(done.is_set,), daemon=True)
    th.start()
    try:
        rc = main(["sim", *argv, "--interface", "virtual", "--channel", channel, "--lockstep"])
    finally:
        done.set()
        th.join(timeout=10)
        port.close()
    assert len(cars) == 1
    return rc, cars[0]


def test_tvhil_sim_holds_a_bounded_trace_however_long_it_runs(
        params: VehicleParams, monkeypatch: pytest.MonkeyPatch, restore_signals: None, tmp_path: Path) -> None:
    """20 s at the defaults (1 kHz recording: 20,000 rows): at most one control period of rows (10) in memory, with
    or without --out; with --out every row is in the file."""
    rc, car = _sim_cli(params, ["constant", "--duration", "20"], monkeypatch)
    assert rc == 0
    assert car.trace.count == 20_000  # every plant step was recorded ...
    assert len(car.trace) <= 10  # ... and only the newest are held
    out = tmp_path / "run.csv"
    rc, car = _sim_cli(params, ["constant", "--duration", "20", "--out", str(out)], monkeypatch)
    assert rc == 0 and car.trace.count == 20_000 and len(car.trace) <= 10
    tr = Trace.read_csv(out)
    assert tr.columns == TRACE_COLUMNS and len(tr) == 20_000
    assert tr["t_s"][-1] == pytest.approx(20.0)


def test_streamed_csv_equals_the_in_memory_writer(
        params: VehicleParams, monkeypatch: pytest.MonkeyPatch, restore_signals: None, tmp_path: Path) -> None:
    """``tvhil sim --out`` (streamed while it runs) writes exactly the bytes the old in-memory writer wrote of the
    same lockstep run (the in-process link, every row kept); Trace.write of the kept rows writes them too."""
    sc = Scenario.from_options(params, "sine-with-dwell", 80.0, duration_s=2.0)
    ref_run = run_in_process(sc, FixedMz(params, 800.0))
    assert ref_run.vehicle.report.misses == 0
    ref = tmp_path / "ref.csv"
    _old_writer(ref, TRACE_COLUMNS, ref_run.car.trace.rows)
    out = tmp_path / "streamed.csv"
    rc, car = _sim_cli(params, ["sine-with-dwell", "--duration", "2", "--out", str(out)], monkeypatch)
    assert rc == 0 and car.trace.count == 2000
    assert out.read_bytes() == ref.read_bytes()
    again = tmp_path / "written.csv"
    ref_run.car.trace.write(again)
    assert again.read_bytes() == ref.read_bytes()


def test_csv_rows_reach_the_file_whole_while_running(tmp_path: Path) -> None:
    """Before close, the file holds the header and whole rows once a flush's worth is pending (by size here, so
    the test does not depend on time); close writes the rest."""
    cols = ["t_s", "a", "b"]
    path = tmp_path / "s.csv"
    w = CsvRowWriter(path, cols, flush_bytes=200, flush_s=1e9)
    assert path.read_bytes() == b"t_s,a,b\r\n"  # the header at once
    rows = [(0.001 * i, 1.0 / (i + 1), -3.5e-17 * i) for i in range(100)]
    for r in rows[:50]:
        w.write(r)
    text = path.read_bytes().decode()
    assert text.endswith("\r\n")  # whole rows only
    n = text.count("\r\n") - 1
    assert 0 < n <= 50
    assert [tuple(float(x) for x in line.split(",")) for line in text.splitlines()[1:]] == rows[:n]
    for r in rows[50:]:
        w.write(r)
    w.close()
    w.close()  # idempotent
    ref = tmp_path / "ref.csv"
    _old_writer(ref, cols, rows)
    assert path.read_bytes() == ref.read_bytes()


def test_parquet_streams_in_row_groups(tmp_path: Path) -> None:
    """``.parquet``: rows in fixed-size row groups, the same values as the in-memory trace."""
    pq = pytest.importorskip("pyarrow.parquet")
    cols = ["t_s", "x"]
    path = tmp_path / "s.parquet"
    w = ParquetRowWriter(path, cols, group_rows=7)
    tr = Trace(cols, keep=3, out=w)
    for i in range(20):
        tr.append((0.01 * i, float(i * i)))
    assert len(tr) == 3 and tr.count == 20 and tr.latest == (0.19, 361.0)
    tr.close()
    f = pq.ParquetFile(path)
    assert f.metadata.num_row_groups == 3
    t = f.read()
    assert t.column_names == cols
    assert np.array_equal(t["x"].to_numpy(), np.arange(20.0) ** 2)


@pytest.mark.parametrize("name, why", [("no/such/dir/run.csv", "does not exist"), ("run.txt", "unknown output format")])
def test_bad_out_fails_before_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str], restore_signals: None,
                                      name: str, why: str) -> None:
    """A --out that cannot be written stops ``tvhil sim`` at once with one error line (exit 2), before arming."""
    rc = main(["sim", "--interface", "virtual", "--channel", f"trace-bad-{next(_channels)}", "--out",
               str(tmp_path / name), "--start-timeout", "30"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("tvhil: error: ") and why in err[0]


class _CountingSink:
    """Counts the scalars logged per entity and keeps the last values (a plain TelemetrySink: no scene)."""

    def __init__(self) -> None:
        self.rows: dict[str, int] = {}
        self.last: dict[str, dict[str, float]] = {}

    def scalars(self, entity: str, t_s: float, values: Any) -> None:
        self.rows[entity] = self.rows.get(entity, 0) + 1
        self.last[entity] = dict(values)

    def close(self) -> None:
        pass


def test_live_telemetry_reads_every_cycle_from_a_bounded_trace(params: VehicleParams,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """With the ring of the long-running car (full after one cycle), the car's telemetry still logs the truth once
    per cycle, the values of the trace's newest row."""
    real_vehicle = Scenario.vehicle

    def bounded(self: Scenario, control_dt_s: float = 0.01) -> SimulatedVehicle:
        return real_vehicle(self, control_dt_s, trace=live_trace(None))

    monkeypatch.setattr(Scenario, "vehicle", bounded)
    sink = _CountingSink()
    link = run_in_process(Scenario.from_options(params, "constant", 80.0, duration_s=1.0), FixedMz(params, 800.0),
                          sink=sink)
    tr = link.car.trace
    assert tr.count == 1000 and len(tr) == LIVE_TRACE_ROWS
    assert sink.rows["vehicle/state"] == link.vehicle.report.cycles == 100
    assert tr.latest is not None
    assert sink.last["vehicle/state"]["vx_mps"] == tr.latest[TRACE_COLUMNS.index("vx_mps")]


def test_the_row_ring_holds_the_newest_rows_in_order() -> None:
    """A kept trace's ring (tvhil.telemetry.trace.RowRing) against a list cut to its last ``keep`` rows, over blocks
    shorter and longer than the ring and straddling its end; the Trace on top reads the same."""
    from tvhil.telemetry.trace import RowRing

    rng = np.random.default_rng(1)
    ring, tr, ref = RowRing(7, 3), Trace(["a", "b", "c"], keep=7), []
    assert len(ring) == 0 and ring.latest() is None and tr.latest is None
    for _ in range(200):
        block = rng.random((int(rng.integers(1, 12)), 3))
        ring.extend(block)
        tr.extend(block)
        ref = (ref + block.tolist())[-7:]
        assert ring.ordered().tolist() == ref and ring.latest() == tuple(ref[-1])
    assert [list(r) for r in tr.rows] == ref and tr.array().tolist() == ref and len(tr) == 7


def test_parquet_row_groups_are_written_off_the_callers_thread(tmp_path: Path) -> None:
    """A full row group goes to a writer thread: the row that fills it returns while the group is still being
    written (here held back until released), rows go on into the other buffer, and close() waits for it. A write
    that fails is one error line at the next full group or at close()."""
    pytest.importorskip("pyarrow")
    cols = ["t_s", "x"]
    w = ParquetRowWriter(tmp_path / "bg.parquet", cols, group_rows=4)
    release, started = threading.Event(), threading.Event()
    real = w._pq.write_table

    def slow(table: Any) -> None:
        started.set()
        assert release.wait(10.0)
        real(table)

    w._pq.write_table = slow
    w.write_block(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 4.0], [3.0, 9.0]]))  # fills the first group
    assert started.wait(10.0) and not release.is_set()  # being written, and the caller is already back
    w.write((4.0, 16.0))  # into the second buffer meanwhile
    release.set()
    w.close()
    assert Trace.read(tmp_path / "bg.parquet")["x"].tolist() == [0.0, 1.0, 4.0, 9.0, 16.0]

    bad = ParquetRowWriter(tmp_path / "bad.parquet", cols, group_rows=2)

    def fail(table: Any) -> None:
        raise OSError("No space left on device")

    bad._pq.write_table = fail
    bad.write_block(np.zeros((2, 2)))  # handed over; fails in the thread
    with pytest.raises(UsageError, match="bad.parquet: cannot write: No space left on device"):
        bad.write_block(np.zeros((2, 2)))  # the next full group reports it
