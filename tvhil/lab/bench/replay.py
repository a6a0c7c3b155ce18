"""``tvhil bench`` section "replay": the RAV4 log replayed as fast as possible, its decoding against cantools
alone, and ``tvhil replay`` start-up included against a bare python-can + cantools loop."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Final

from tvhil.can.transport import LogSource
from tvhil.errors import TvhilError
from tvhil.replay.log_replay import ReplayResult, prepare, run_replay
from tvhil.replay.mapped import MappedCarState


def default_rav4_dir() -> Path:
    """Where the RAV4 sample lives: ``../shared/data/real-logs/toyota_rav4_2017`` beside the source checkout
    (or ``$TVHIL_REAL_LOGS/toyota_rav4_2017``)."""
    import os

    env = os.environ.get("TVHIL_REAL_LOGS")
    if env:
        return Path(env) / "toyota_rav4_2017"
    return Path(__file__).resolve().parents[4] / "shared" / "data" / "real-logs" / "toyota_rav4_2017"


RAV4_LOG = "rav4_2017_comma2k19_seg40_bus0.log"
RAV4_DBC = "toyota_new_mc_pt_generated.dbc"


def replay_benchmark(quick: bool = False, data_dir: Path | None = None) -> dict[str, Any]:
    """``tvhil bench`` section "replay": the 60 s RAV4 log (53,800 frames) replayed as fast as possible, and the
    decoding part against cantools alone on the same frames, measured side by side in one run.

    * ``replay_wall_s``: ``tvhil replay`` end to end (read, decode, 4,974 controller cycles with the lqr controller,
      command log and CSV written to a temporary folder); best of 1 (quick) or 3 runs. Target < 3 s.
      ``replay_cpu_s``: the same runs' process CPU time (what a busy machine's wall time hides).
    * ``decode_mapped_s``: :meth:`MappedCarState.take` over all frames in memory (skip by ID, extract the mapped
      signals) plus one :meth:`MappedCarState.cycle` per trigger (SI conversion, freshness);
      ``decode_cantools_s``: cantools' ``decode_message`` alone on the frames of the mapped messages (the same
      frames; cantools is handed the ID filter for free). Best of 3 (quick) or 7, interleaved. Target: ratio <= 2.
    * ``startup_included_*``: ``tvhil replay`` as a user runs it, a fresh process with start-up included, against a
      fresh process running the bare python-can + cantools loop over the same file (:func:`startup_included`);
      best of 3 (quick) or 5 interleaved pairs. Target: ``startup_included_ratio`` <= 1.5 (issue 18). The full run
      adds ``startup_included_controller_off_*``: the same with ``--controller off`` (equal split: the replay's own
      machinery without the control law, its imports and its start-up).
    """
    import tempfile

    d = data_dir or default_rav4_dir()
    log, dbc = d / RAV4_LOG, d / RAV4_DBC
    if not log.is_file() or not dbc.is_file():
        return {"skipped": f"the RAV4 sample is not at {d} (set TVHIL_REAL_LOGS)"}
    map_ref = "toyota_rav4_2017"
    runs = 1 if quick else 3
    best = best_cpu = math.inf
    res: ReplayResult | None = None
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(runs):
            prep = prepare(dbc, map_ref)
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_replay(log, prep, out_log=Path(tmp) / "cmds.log", out_csv=Path(tmp) / "cycles.csv")
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
    assert res is not None
    frames = list(LogSource(log))
    prep = prepare(dbc, map_ref)
    assert prep.smap is not None
    smap = prep.smap
    wanted = {smap.decoder.message_info(m).frame_id for m in smap.messages()}
    subset = [(f.arbitration_id, f.data) for f in frames if f.arbitration_id in wanted]
    cantools_decode = smap.decoder.cantools_decoder()

    def mapped() -> None:
        st = MappedCarState(prep.codec, smap)
        take, cyc = st.take, st.cycle
        for f in frames:
            if take(f):
                cyc(f.timestamp_s)

    def reference() -> None:
        for fid, data in subset:
            cantools_decode(fid, data, decode_choices=False)

    reps = 3 if quick else 7
    t_map = t_ref = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        mapped()
        t1 = time.perf_counter()
        reference()
        t2 = time.perf_counter()
        t_map = min(t_map, t1 - t0)
        t_ref = min(t_ref, t2 - t1)
    return {
        "log_frames": res.frames,
        "log_s": res.log_s,
        "cycles": res.cycles,
        "replay_wall_s": best,
        "replay_cpu_s": best_cpu,
        "replay_x_realtime": res.log_s / best,
        "replay_frames_per_s": res.frames / best,
        "decode_mapped_s": t_map,
        "decode_cantools_s": t_ref,
        "decode_frames_all": len(frames),
        "decode_frames_mapped": len(subset),
        "decode_ratio_mapped_over_cantools": t_map / t_ref,
        **startup_included(log, dbc, map_ref, runs=3 if quick else 5),
        **({} if quick else startup_included(log, dbc, map_ref, runs=5, extra_args=("--controller", "off"),
                                             prefix="startup_included_controller_off_")),
        "target": "60 s RAV4 log replayed in < 3 s; decoding <= 2x cantools alone on the same frames (issue 7); "
                  "tvhil replay <= 1.5x the bare can.LogReader + cantools loop, start-up included (issue 18)",
    }


#: the baseline of :func:`startup_included`: the loop a user would write to read a log and decode it with python-can
#: and cantools (every frame whose identifier the DBC knows, cantools' defaults; the RAV4 DBC, like most production
#: DBCs, loads only with ``strict=False``); argv: LOG DBC; prints the number of frames decoded
BARE_DECODE_LOOP: Final = """\
import sys

import can
import cantools

db = cantools.database.load_file(sys.argv[2], strict=False)
known = {m.frame_id for m in db.messages}
decoded = 0
for msg in can.LogReader(sys.argv[1]):
    if msg.arbitration_id in known:
        try:
            db.decode_message(msg.arbitration_id, msg.data)
        except cantools.database.DecodeError:
            continue
        decoded += 1
print(decoded)
"""


def startup_included(
    log: Path, dbc: Path, map_ref: str, runs: int = 5, *, extra_args: tuple[str, ...] = (),
    tvhil_root: Path | None = None, prefix: str = "startup_included_",
) -> dict[str, Any]:
    """``tvhil replay LOG --dbc DBC --map MAP --out cmds.log --csv cycles.csv`` (the defaults otherwise: the lqr
    controller, no telemetry; outputs to a temporary folder; ``extra_args`` appended) as a fresh process, start-up
    included, against a fresh process running :data:`BARE_DECODE_LOOP` over the same file: wall time (and the
    process's CPU time, user + system) of each, best of ``runs`` interleaved pairs (the order alternating, so a
    drift of the machine's load hits both), and their ratio. Keys: ``prefix`` + ``ratio`` (replay wall over bare
    wall), ``replay_wall_s``, ``bare_wall_s``, ``cpu_ratio``, ``replay_cpu_s``, ``bare_cpu_s``, ``runs``,
    ``bare_decoded_frames`` (what the bare loop decoded: every frame of an identifier in the DBC). ``tvhil_root``:
    the folder holding the ``tvhil`` package to run (default: this one's, put first on the child's ``PYTHONPATH``,
    so a checkout measures itself, not an installed copy).

    Both children run with byte-code caching on, into a temporary ``PYTHONPYCACHEPREFIX`` that one untimed run of
    each fills first: the state of an installed copy (with ``PYTHONDONTWRITEBYTECODE`` set, as in some development
    shells, every replay would compile tvhil's sources anew, which no installation does; the bare loop's libraries
    would not be compiled at all). Nothing is written into the source tree.

    Raises:
        TvhilError: a process failed (its last line of stderr in the message).
    """
    import os
    import resource
    import subprocess
    import sys
    import tempfile

    root = tvhil_root or Path(__file__).resolve().parents[3]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH")) if p)
    env.pop("PYTHONDONTWRITEBYTECODE", None)

    def timed(cmd: list[str], cwd: str) -> tuple[float, float, str]:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise TvhilError(f"bench: {' '.join(cmd[:4])} ... failed (exit {proc.returncode}): {last}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        return wall, cpu, proc.stdout

    walls: dict[str, list[float]] = {"replay": [], "bare": []}
    cpus: dict[str, list[float]] = {"replay": [], "bare": []}
    decoded = 0
    with tempfile.TemporaryDirectory() as tmp:
        env["PYTHONPYCACHEPREFIX"] = str(Path(tmp) / "pycache")
        cmds = {
            "replay": [sys.executable, "-m", "tvhil.cli", "replay", str(log), "--dbc", str(dbc), "--map", map_ref,
                       "--out", str(Path(tmp) / "cmds.log"), "--csv", str(Path(tmp) / "cycles.csv"), *extra_args],
            "bare": [sys.executable, "-c", BARE_DECODE_LOOP, str(log), str(dbc)],
        }
        for cmd in cmds.values():  # untimed: fills the byte-code cache
            timed(cmd, tmp)
        for k in range(runs):
            for name in (("replay", "bare") if k % 2 == 0 else ("bare", "replay")):
                wall, cpu, out = timed(cmds[name], tmp)
                walls[name].append(wall)
                cpus[name].append(cpu)
                if name == "bare":
                    decoded = int(out.split()[-1])
    replay_wall, bare_wall = min(walls["replay"]), min(walls["bare"])
    replay_cpu, bare_cpu = min(cpus["replay"]), min(cpus["bare"])
    figures = {
        "ratio": replay_wall / bare_wall, "replay_wall_s": replay_wall, "bare_wall_s": bare_wall,
        "cpu_ratio": replay_cpu / bare_cpu, "replay_cpu_s": replay_cpu, "bare_cpu_s": bare_cpu, "runs": runs,
        "bare_decoded_frames": decoded,
    }
    return {prefix + k: v for k, v in figures.items()}
