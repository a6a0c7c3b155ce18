"""A Rerun recording file read back (entities, time columns, scalars), for tests and checks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


Array = NDArray[np.float64]


@dataclass
class RrdEntity:
    """One entity of a recording read back: its rows in time order and what they hold."""

    path: str
    times: dict[str, Array]
    scalars: Array | None
    components: set[str]
    rows: int
    static: bool


@dataclass
class RrdContents:
    """A recording file read back with :func:`read_rrd`."""

    application_ids: list[str]
    recording_ids: list[str]
    blueprints: int
    entities: dict[str, RrdEntity]


def read_rrd(path: Path) -> RrdContents:
    """Every entity of the (first) recording in ``path``: time columns in seconds, scalar values, row counts.

    Uses ``rerun.chunk.RrdReader`` (rerun 0.41) and the chunks' Arrow record batches.
    """
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    recs = reader.recordings()
    parts: dict[str, list[tuple[dict[str, Array], Array | None, set[str], int, bool]]] = {}
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        ent = chunk.entity_path.lstrip("/")
        times: dict[str, Array] = {}
        values: Array | None = None
        comps: set[str] = set()
        for i, fld in enumerate(rb.schema):
            meta = {k.decode(): v.decode() for k, v in (fld.metadata or {}).items()}
            kind = meta.get("rerun:kind")
            col = rb.column(i)
            if kind == "index":
                raw = col.cast("int64").to_numpy(zero_copy_only=False).astype(np.float64)
                times[fld.name] = raw * 1e-9
            elif kind == "data":
                comps.add(fld.name)
                if fld.name == "Scalars:scalars":
                    values = np.array([x[0] if x else math.nan for x in col.to_pylist()], dtype=np.float64)
        parts.setdefault(ent, []).append((times, values, comps, chunk.num_rows, chunk.is_static))
    entities: dict[str, RrdEntity] = {}
    for ent, chunks in parts.items():
        temporal = [c for c in chunks if not c[4]]
        comps = set().union(*(c[2] for c in chunks))
        if not temporal:
            entities[ent] = RrdEntity(ent, {}, None, comps, sum(c[3] for c in chunks), True)
            continue
        names = set(temporal[0][0])
        times = {n: np.concatenate([c[0][n] for c in temporal if n in c[0]]) for n in names}
        vals_list = [c[1] for c in temporal if c[1] is not None]
        vals = np.concatenate(vals_list) if vals_list else None
        rows = sum(c[3] for c in temporal)
        main = "sim_time" if "sim_time" in times else sorted(times)[0] if times else None
        if main is not None and len(times[main]) == rows:
            order = np.argsort(times[main], kind="stable")
            times = {n: a[order] if len(a) == rows else a for n, a in times.items()}
            if vals is not None and len(vals) == rows:
                vals = vals[order]
        entities[ent] = RrdEntity(ent, times, vals, comps, rows, False)
    return RrdContents([r.application_id for r in recs], [r.recording_id for r in recs], len(reader.blueprints()),
                       entities)
