"""Column-wise time series: append rows cheaply, export numpy arrays and CSV (or Parquet when pyarrow exists)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from tvhil.errors import UsageError


class Trace:
    """A table with fixed columns, filled row by row (rows are tuples in column order)."""

    def __init__(self, columns: Sequence[str]) -> None:
        self.columns = list(columns)
        self._index = {c: i for i, c in enumerate(self.columns)}
        if len(self._index) != len(self.columns):
            raise ValueError("duplicate column names")
        self.rows: list[tuple[float, ...]] = []
        self._arrays: dict[str, NDArray[np.float64]] | None = None

    def append(self, row: tuple[float, ...]) -> None:
        """Add one row (same order as ``columns``)."""
        self.rows.append(row)
        self._arrays = None

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, column: str) -> NDArray[np.float64]:
        if self._arrays is None:
            data = np.array(self.rows, dtype=np.float64).reshape(len(self.rows), len(self.columns))
            self._arrays = {c: data[:, i] for c, i in self._index.items()}
        return self._arrays[column]

    def __contains__(self, column: object) -> bool:
        return column in self._index

    @classmethod
    def read_csv(cls, path: Path) -> "Trace":
        """A trace written by :meth:`write` as CSV (floats round-trip exactly)."""
        try:
            with open(path, newline="") as fh:
                reader = csv.reader(fh)
                tr = cls(next(reader))
                for row in reader:
                    tr.append(tuple(float(x) for x in row))
        except (OSError, StopIteration, ValueError) as exc:
            raise UsageError(f"{path}: not a tvhil trace CSV: {exc}") from None
        return tr

    def write(self, path: Path) -> None:
        """Write as CSV (``.csv``) or Parquet (``.parquet``, needs pyarrow)."""
        suffix = path.suffix.lower()
        if suffix == ".csv":
            write_csv(path, self.columns, self.rows)
        elif suffix == ".parquet":
            try:
                import pyarrow as pa
                import pyarrow.parquet as pq
            except ImportError:
                raise UsageError(f"{path}: Parquet output needs pyarrow (pip install 'tvhil[parquet]')") from None
            table = pa.table({c: self[c] for c in self.columns})
            pq.write_table(table, path)
        else:
            raise UsageError(f"{path}: unknown output format {suffix!r} (use .csv or .parquet)")


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[Sequence[float]]) -> None:
    """CSV with a header row; floats in repr precision (lossless)."""
    try:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(columns)
            w.writerows(rows)
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror}") from None
