"""Column-wise time series: cheap row appends, numpy export, CSV (or Parquet) written at the end or streamed.

Design notes: docs/design/telemetry.md."""

from __future__ import annotations

import csv
import threading
import time
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, TextIO

import numpy as np
from numpy.typing import NDArray

from tvhil.errors import UsageError


class RowWriter(Protocol):
    """Where a trace's rows go as they are appended (:func:`open_row_writer`)."""

    def write(self, row: Sequence[float]) -> None:
        """One row, in the writer's column order."""

    def write_block(self, rows: NDArray[np.float64]) -> None:
        """Rows (a 2-D array, one row per line, the writer's column order), as :meth:`write` of each."""

    def close(self) -> None:
        """Write out what is pending and close the file (idempotent)."""


class _LineSink:
    """The file-like object the csv module formats into: ``write(line)`` calls ``collect(line)``."""

    __slots__ = ("write",)

    def __init__(self, collect: Callable[[str], None]) -> None:
        self.write = collect


class CsvRowWriter:
    """CSV with a header row, floats in repr precision (``str(float)``: lossless), rows streamed as they come.

    The header goes out at once. Rows collect in memory until ``flush_bytes`` of text are pending or ``flush_s``
    seconds of wall time have passed since the last flush (checked on each row), then go to the file in one write
    and are flushed to the operating system, so the file only ever holds whole rows (but for a kill in the middle of
    that write) and what it holds is at most about a second old. :meth:`close` writes the rest.
    """

    def __init__(self, path: Path, columns: Sequence[str], *, flush_bytes: int = 1 << 16, flush_s: float = 1.0) -> None:
        self.path = path
        self.rows = 0
        self._pending: list[str] = []
        self._pending_bytes = 0
        self._flush_bytes = flush_bytes
        self._flush_s = flush_s
        self._fh: TextIO | None = None
        self._t_flush = time.monotonic()
        try:
            self._fh = open(path, "w", newline="")
        except OSError as exc:
            raise UsageError(f"{path}: cannot write: {exc.strerror}") from None
        self._w = csv.writer(_LineSink(self._collect))  # formats each row into one whole line
        self._w.writerow(columns)
        self.flush()

    def _collect(self, line: str) -> None:
        self._pending.append(line)
        self._pending_bytes += len(line)

    def write(self, row: Sequence[float]) -> None:
        """Format one row; flush when enough is pending or a second has passed."""
        self._w.writerow(row)
        self.rows += 1
        if self._pending_bytes >= self._flush_bytes or time.monotonic() - self._t_flush >= self._flush_s:
            self.flush()

    def write_block(self, rows: NDArray[np.float64]) -> None:
        """Format the rows of a 2-D array (each float as :meth:`write` formats it); then flush as :meth:`write`."""
        self._w.writerows(rows.tolist())
        self.rows += len(rows)
        if self._pending_bytes >= self._flush_bytes or time.monotonic() - self._t_flush >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        """Write the pending rows and flush them to the operating system."""
        fh = self._fh
        if fh is None:
            return
        try:
            fh.write("".join(self._pending))
            fh.flush()
        except OSError as exc:
            raise UsageError(f"{self.path}: cannot write: {exc.strerror}") from None
        self._pending.clear()
        self._pending_bytes = 0
        self._t_flush = time.monotonic()

    def close(self) -> None:
        """Write the rest and close the file."""
        fh = self._fh
        if fh is None:
            return
        try:
            self.flush()
        finally:
            self._fh = None
            fh.close()


class ParquetRowWriter:
    """Parquet (needs pyarrow), one row group per ``group_rows`` rows: rows fill a fixed numpy buffer
    (``group_rows`` x columns float64: 5.6 MB for the car's 70 columns) that is written out when full and on
    :meth:`close`. The file is readable once closed (Parquet's footer comes last).

    A full buffer is written by a background thread while rows go on into a second buffer: written in the caller's
    thread, a group of 10,000 rows stalled the car's loop for 20-90 ms (building the table and compressing it) every
    10 s of a 1 kHz trace, 20-90 periods of a 1 kHz real-time run. pyarrow releases the interpreter lock while it
    encodes and writes. A failed write is raised (as one error line) by the next write that fills a buffer, or by
    :meth:`close`."""

    def __init__(self, path: Path, columns: Sequence[str], *, group_rows: int = 10_000) -> None:
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise UsageError(f"{path}: Parquet output needs pyarrow (pip install 'tvhil[parquet]')") from None
        self.path = path
        self.rows = 0
        self.columns = list(columns)
        self._pa = pa
        self._schema = pa.schema([(c, pa.float64()) for c in self.columns])
        self._bufs = [np.empty((group_rows, len(self.columns)), dtype=np.float64) for _ in range(2)]
        self._buf = self._bufs[0]
        self._n = 0
        self._worker: threading.Thread | None = None
        self._failure: str | None = None
        try:
            self._pq: Any = pq.ParquetWriter(str(path), self._schema)
        except OSError as exc:
            raise UsageError(f"{path}: cannot write: {exc}") from None

    def write(self, row: Sequence[float]) -> None:
        """Buffer one row; hand a row group to the writer thread when the buffer is full."""
        self._buf[self._n] = row
        self._n += 1
        self.rows += 1
        if self._n == len(self._buf):
            self._hand_over()

    def write_block(self, rows: NDArray[np.float64]) -> None:
        """Buffer the rows of a 2-D array (copied in slices, not row by row); hand row groups over as they fill."""
        i = 0
        while i < len(rows):
            buf = self._buf
            take = min(len(rows) - i, len(buf) - self._n)
            buf[self._n:self._n + take] = rows[i:i + take]
            self._n += take
            self.rows += take
            i += take
            if self._n == len(buf):
                self._hand_over()

    def _join(self) -> None:
        """Wait for the writer thread's group (long done, in a loop that fills a group in seconds); raise its error."""
        if self._worker is not None:
            self._worker.join()
            self._worker = None
        if self._failure is not None:
            raise UsageError(f"{self.path}: cannot write: {self._failure}")

    def _hand_over(self) -> None:
        """The full buffer to the writer thread; rows go on into the other one."""
        self._join()
        full, n = self._buf, self._n
        self._buf = self._bufs[1] if full is self._bufs[0] else self._bufs[0]
        self._n = 0
        self._worker = threading.Thread(target=self._write_group, args=(full, n), name="parquet-row-group",
                                        daemon=True)
        self._worker.start()

    def _write_group(self, buf: NDArray[np.float64], n: int) -> None:
        if n == 0:
            return
        block = buf[:n]
        table = self._pa.Table.from_arrays([block[:, i].copy() for i in range(block.shape[1])], schema=self._schema)
        try:
            self._pq.write_table(table)
        except OSError as exc:
            self._failure = str(exc)

    def close(self) -> None:
        """Write the last row group and the footer."""
        if self._pq is None:
            return
        try:
            self._join()
            self._write_group(self._buf, self._n)
            self._n = 0
            if self._failure is not None:
                raise UsageError(f"{self.path}: cannot write: {self._failure}")
        finally:
            self._pq.close()
            self._pq = None


def open_row_writer(path: Path, columns: Sequence[str]) -> CsvRowWriter | ParquetRowWriter:
    """A streaming writer for ``path`` by its suffix: ``.csv`` or ``.parquet`` (one error line otherwise)."""
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return CsvRowWriter(path, columns)
    if suffix == ".parquet":
        return ParquetRowWriter(path, columns)
    raise UsageError(f"{path}: unknown output format {suffix!r} (use .csv or .parquet)")


class RowRing:
    """The newest ``keep`` rows of a table in one float64 array (keep x columns), written in place: appending a
    block of rows is one or two slice copies, with no Python object per value (a deque of tuples cost 20 us per
    10-row block of the car's 70 columns, every 10 ms control cycle)."""

    __slots__ = ("_buf", "_head", "_n")

    def __init__(self, keep: int, n_columns: int) -> None:
        self._buf: NDArray[np.float64] = np.empty((keep, n_columns))
        self._head = 0  # where the next row goes
        self._n = 0  # rows held

    def __len__(self) -> int:
        return self._n

    def extend(self, rows: NDArray[np.float64]) -> None:
        """Add the rows of a 2-D array (copied), the oldest falling out once ``keep`` are held."""
        buf = self._buf
        keep = len(buf)
        m = len(rows)
        if m >= keep:
            buf[:] = rows[m - keep:]
            self._head, self._n = 0, keep
            return
        first = min(m, keep - self._head)
        buf[self._head:self._head + first] = rows[:first]
        buf[:m - first] = rows[first:]
        self._head = (self._head + m) % keep
        self._n = min(keep, self._n + m)

    def ordered(self) -> NDArray[np.float64]:
        """The rows held, oldest first (a copy)."""
        if self._n < len(self._buf):
            return self._buf[: self._n].copy()
        return np.concatenate((self._buf[self._head:], self._buf[: self._head]))

    def latest(self) -> tuple[float, ...] | None:
        """The newest row (None before the first)."""
        if self._n == 0:
            return None
        return tuple(self._buf[self._head - 1].tolist())


class Trace:
    """A table with fixed columns, filled row by row or block by block.

    ``keep``: hold only the newest ``keep`` rows (a :class:`RowRing`; None: every row). ``out``: also
    hand every row to this writer as it is appended (:meth:`close` closes it). :attr:`count` is the number of rows
    appended in all, ``len()`` the number held.

    A trace that holds every row keeps them in one float64 array (rows x columns, grown by doubling, or sized up
    front by ``capacity`` when the number of rows is known): appending a block is one copy, a column is a view of
    that array (read-only), and :attr:`rows`, the rows as tuples of floats, is built only when asked for.
    """

    def __init__(self, columns: Sequence[str], *, keep: int | None = None, out: RowWriter | None = None,
                 capacity: int = 0) -> None:
        self.columns = list(columns)
        self._index = {c: i for i, c in enumerate(self.columns)}
        if len(self._index) != len(self.columns):
            raise ValueError("duplicate column names")
        if keep is not None and keep < 1:
            raise ValueError("keep must be >= 1 row")
        self.keep = keep
        self.count = 0
        self.out = out
        self._ring: RowRing | None = None if keep is None else RowRing(keep, len(self.columns))
        #: every row held (keep None): the first ``count`` rows of this array
        self._data: NDArray[np.float64] = np.empty((max(0, capacity) if keep is None else 0, len(self.columns)))
        self._arrays: dict[str, NDArray[np.float64]] | None = None
        self._rows: list[tuple[float, ...]] | None = None

    def _reserve(self, n: int) -> NDArray[np.float64]:
        """Room for ``n`` more rows; the array's rows from ``count`` on."""
        need = self.count + n
        if need > len(self._data):
            grown = np.empty((max(need, 2 * len(self._data), 1024), len(self.columns)))
            grown[: self.count] = self._data[: self.count]
            self._data = grown
        self._arrays = None
        self._rows = None
        return self._data[self.count: need]

    def append(self, row: tuple[float, ...]) -> None:
        """Add one row (same order as ``columns``)."""
        if self._ring is not None:
            self._ring.extend(np.asarray(row, dtype=np.float64).reshape(1, -1))
        else:
            self._reserve(1)[0] = row
        self.count += 1
        if self.out is not None:
            self.out.write(row)

    def extend(self, rows: NDArray[np.float64]) -> None:
        """Add the rows of a 2-D float array (columns as ``columns``) at once, as :meth:`append` of each would
        (copied: callers reuse their buffers), and hand them to the writer as one block."""
        if self._ring is not None:
            self._ring.extend(rows)
        else:
            self._reserve(len(rows))[:] = rows
        self.count += len(rows)
        if self.out is not None:
            self.out.write_block(rows)

    @property
    def rows(self) -> Sequence[tuple[float, ...]]:
        """The rows held, oldest first, as tuples of floats (a ring's: built on each call; else built on first use,
        cached)."""
        if self._ring is not None:
            return list(map(tuple, self._ring.ordered().tolist()))
        if self._rows is None:
            self._rows = list(map(tuple, self.array().tolist()))
        return self._rows

    def array(self) -> NDArray[np.float64]:
        """The rows held as one 2-D float64 array (rows x columns, read-only; a ring's rows are copied)."""
        if self._ring is not None:
            return self._ring.ordered()
        data = self._data[: self.count]
        data.flags.writeable = False
        return data

    @property
    def latest(self) -> tuple[float, ...] | None:
        """The newest row (None before the first)."""
        if self._ring is not None:
            return self._ring.latest()
        return tuple(self._data[self.count - 1].tolist()) if self.count else None

    def close(self) -> None:
        """Close the streaming writer (if any): everything appended is then in its file."""
        out, self.out = self.out, None
        if out is not None:
            out.close()

    def __len__(self) -> int:
        return len(self._ring) if self._ring is not None else self.count

    def __getitem__(self, column: str) -> NDArray[np.float64]:
        if self._arrays is None:
            data = self.array()
            self._arrays = {c: data[:, i] for c, i in self._index.items()}
        return self._arrays[column]

    def __contains__(self, column: object) -> bool:
        return column in self._index

    @classmethod
    def read_csv(cls, path: Path) -> "Trace":
        """A trace written by :meth:`write` (or streamed by :class:`CsvRowWriter`) as CSV (floats round-trip
        exactly)."""
        try:
            with open(path, newline="") as fh:
                reader = csv.reader(fh)
                tr = cls(next(reader))
                for row in reader:
                    tr.append(tuple(float(x) for x in row))
        except (OSError, StopIteration, ValueError) as exc:
            raise UsageError(f"{path}: not a tvhil trace CSV: {exc}") from None
        return tr

    @classmethod
    def read_parquet(cls, path: Path) -> "Trace":
        """A trace written as Parquet by :meth:`write` or :class:`ParquetRowWriter` (needs pyarrow)."""
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise UsageError(f"{path}: reading Parquet needs pyarrow (pip install 'tvhil[parquet]')") from None
        try:
            table = pq.read_table(str(path))
        except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
            raise UsageError(f"{path}: not a tvhil trace Parquet file: {exc}") from None
        tr = cls(table.column_names)
        if table.num_rows:
            tr.extend(np.column_stack([table.column(i).to_numpy().astype(np.float64)
                                       for i in range(table.num_columns)]))
        return tr

    @classmethod
    def read(cls, path: Path) -> "Trace":
        """A trace file by its suffix: ``.parquet`` (:meth:`read_parquet`), else CSV (:meth:`read_csv`)."""
        return cls.read_parquet(path) if Path(path).suffix.lower() == ".parquet" else cls.read_csv(path)

    def write(self, path: Path) -> None:
        """Write the rows held as CSV (``.csv``) or Parquet (``.parquet``, needs pyarrow)."""
        w = open_row_writer(path, self.columns)
        try:
            if self._ring is not None:
                if len(self._ring):
                    w.write_block(self._ring.ordered())
            elif self.count:
                w.write_block(self.array())
        finally:
            w.close()
