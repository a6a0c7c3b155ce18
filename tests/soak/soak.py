"""Soak: the car and the controller as two processes at their defaults (``tvhil sim`` recording every plant step,
``tvhil run``), real time at 100 Hz over udp_multicast inside a private network namespace, for an hour by default.
Not part of the default test run.

    sudo python tests/soak/soak.py [--minutes 60] [--fifo] [--trace] [--out DIR]

From :data:`BARE_START_S` after the start to the end of the run, a third, bare process sleeps to the same 10 ms
deadlines under the same scheduling policy (:func:`tvhil.lab.bench.machine_probe.timer_wakeup`): its wake-ups later than one
period are the misses the machine itself imposes on any loop of that period. It starts late so that it does not
count the wake-ups the nodes' start-up (two interpreters importing on these cores) delays: the car's misses are
counted from its arming, after that start-up. Reported (and written to DIR/soak.json):

- memory: VmRSS of both processes sampled every 5 s; growth from the end of the first minute to the end, and to the
  highest sample after it;
- ``loop_misses_over_floor``: the car's deadline misses (commands later than one period) minus the bare process's
  late wake-ups scaled to the car's number of periods (:func:`tvhil.lab.bench.machine_probe.loop_misses_over_floor`, the
  definition ``tvhil bench`` uses too);
- round-trip latency percentiles, and the CPU time the hypervisor stole (``/proc/stat``, every second) against the
  times of the miss streaks.

Exits 0 when both processes grew by less than 10 MB (highest sample), ``loop_misses_over_floor <= 0`` and the
round trip's p99 is within one period (``round_trip_p99_within_period``: the bench's real-time targets), 1 otherwise.
``--fifo`` runs all three under SCHED_FIFO (``chrt -f 20``). ``--trace`` also streams the car's trace to
DIR/car.csv (``tvhil sim --out``: about 1 kB a row, 3.5 GB an hour at the default 1 kHz recording).
``--docs PAGE.md`` writes the figures into PAGE between its ``<!-- tvhil soak: begin -->`` and ``<!-- tvhil soak:
end -->`` lines after the run (:mod:`tvhil.lab.bench.docs_page`; the markers are checked before the run);
``--from-json DIR/soak.json --docs PAGE.md`` renders an earlier run's figures and runs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from tvhil.lab.bench.machine_probe import cpu_times, loop_misses_over_floor, machine_facts  # noqa: E402  (the repository's own, run as a script)
from tvhil.lab.bench import docs_page  # noqa: E402
from tvhil.errors import TvhilError  # noqa: E402

SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
PERIOD_S = 0.01
#: memory growth is measured from this long after the start (imports, arming, first allocations done), s
SETTLE_S = 60.0
SAMPLE_S = 5.0
MAX_GROWTH_MB = 10.0
#: the bare process starts this long after the nodes (their imports and arming done), s
BARE_START_S = 10.0


def rss_kb(pid: int) -> int:
    """Resident set size of ``pid``, kB (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def inside(minutes: float, out: Path, fifo: bool, trace: bool) -> int:
    """The soak itself (runs inside the namespace; under SCHED_FIFO with ``fifo``, which the children inherit)."""
    bus = ["--interface", "udp_multicast", "--channel", "239.74.0.20", "--realtime"]
    exe = [sys.executable, "-m", "tvhil.cli"]
    n_periods = int(round((minutes * 60 - BARE_START_S) / PERIOD_S))
    tvc = subprocess.Popen(exe + ["run", *bus, "--summary-json", str(out / "tvc.json")], stdout=subprocess.DEVNULL)
    car = subprocess.Popen(exe + ["sim", "double-lane-change", "--duration", str(minutes * 60), *bus,
                                  "--summary-json", str(out / "car.json"),
                                  *(["--out", str(out / "car.csv")] if trace else [])], stdout=subprocess.DEVNULL)
    t_launch = time.monotonic()
    started_utc = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    bare: subprocess.Popen[str] | None = None
    try:
        time.sleep(BARE_START_S)
        bare = subprocess.Popen([sys.executable, "-m", "tvhil.lab.bench.machine_probe", "wakeup", str(n_periods),
                                 str(PERIOD_S)], stdout=subprocess.PIPE, text=True)
        return _watch(minutes, out, fifo, trace, tvc, car, bare, t_launch, started_utc)
    finally:
        for p in (car, tvc, bare):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


def _watch(minutes: float, out: Path, fifo: bool, trace: bool, tvc: subprocess.Popen[bytes],
           car: subprocess.Popen[bytes], bare: subprocess.Popen[str], t_launch: float, started_utc: str) -> int:
    steal_s: list[tuple[float, float]] = []  # (monotonic time, % stolen in the second before it)
    last = cpu_times()
    samples: list[dict[str, float]] = []
    next_sample = t_launch + SAMPLE_S
    while car.poll() is None:
        time.sleep(1.0)
        now_ct = cpu_times()
        if now_ct is not None and last is not None and now_ct[0] > last[0]:
            steal_s.append((time.monotonic(), 100.0 * (now_ct[1] - last[1]) / (now_ct[0] - last[0])))
        last = now_ct
        if time.monotonic() >= next_sample and car.poll() is None:
            next_sample += SAMPLE_S
            samples.append({"t_s": time.monotonic() - t_launch, "car": rss_kb(car.pid), "tvc": rss_kb(tvc.pid)})
    t_car_end = time.monotonic()
    tvc.send_signal(signal.SIGTERM)
    tvc.wait(timeout=30)
    bare_out, _ = bare.communicate(timeout=120)
    wake = json.loads(bare_out)
    c = json.loads((out / "car.json").read_text())
    t = json.loads((out / "tvc.json").read_text())
    after = [s for s in samples if s["t_s"] >= SETTLE_S]
    if len(after) < 2:
        print(f"soak: the run ended {t_car_end - t_launch:.0f} s after the start: too short to measure memory growth "
              f"after the first {SETTLE_S:.0f} s", file=sys.stderr)
        return 2
    base, end = after[0], after[-1]
    growth = {k: (end[k] - base[k]) / 1024 for k in ("car", "tvc")}
    peak_growth = {k: (max(s[k] for s in after) - base[k]) / 1024 for k in ("car", "tvc")}
    over_floor = loop_misses_over_floor(int(c["misses"]), int(c["cycles"]), wake["over_period"], wake["n"])
    lat = c["latency"]
    # misses against stolen CPU: cycle k of the car ran at about t_end - run_wall_s + k * period (within ~1 s)
    t_start = t_car_end - float(c["run_wall_s"])
    stolen_seconds = [ts for ts, pct in steal_s if pct > 10.0]
    miss_times = [t_start + k * float(c["period_s"]) for k in c.get("missing_starts", [])]
    near = sum(1 for tm in miss_times if any(abs(tm - ts) <= 1.5 for ts in stolen_seconds))
    steal_pcts = [pct for ts, pct in steal_s if ts >= t_start]
    result: dict[str, Any] = {
        "minutes": minutes, "period_s": PERIOD_S, "fifo": fifo, "trace_streamed": trace, "started_utc": started_utc,
        "machine": machine_facts(),
        "cycles": c["cycles"], "deadline_misses": c["misses"], "fallback_events": c["fallback_events"],
        "bare_wakeups": wake["n"], "bare_late_over_period": wake["over_period"],
        "loop_misses_over_floor": over_floor, "bare_wakeup_late_us": wake,
        "latency_us": lat, "controller_step_us": t["step_time"],
        "rss_growth_mb": growth, "rss_peak_growth_mb": peak_growth,
        "rss_at_settle_mb": {k: base[k] / 1024 for k in ("car", "tvc")}, "settle_s": base["t_s"],
        "rss_samples_kb": samples,
        "cpu_steal_pct_mean": sum(steal_pcts) / max(len(steal_pcts), 1),
        "cpu_steal_pct_max_1s": max(steal_pcts, default=0.0), "seconds_over_10pct_steal": len(stolen_seconds),
        "miss_starts": len(miss_times), "miss_starts_near_steal": near,
        "miss_start_times_s": [round(tm - t_start, 3) for tm in miss_times],
    }
    result["round_trip_p99_within_period"] = rt_ok = bool(lat["p99_us"] <= PERIOD_S * 1e6)
    ok = max(peak_growth.values()) < MAX_GROWTH_MB and over_floor <= 0 and rt_ok
    result["pass"] = ok
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    policy = "SCHED_FIFO" if fifo else "normal scheduler"
    print(f"soak {minutes:g} min at 100 Hz real time, two processes over udp_multicast, {policy}, car at its default "
          f"recording{' streamed to ' + str(out / 'car.csv') if trace else ''}: {c['cycles']} cycles, "
          f"{c['fallback_events']} inverter fallbacks")
    print(f"memory growth from {base['t_s']:.0f} s to the end: car {growth['car']:+.1f} MB (highest "
          f"{peak_growth['car']:+.1f}), controller {growth['tvc']:+.1f} MB (highest {peak_growth['tvc']:+.1f}), "
          f"from {base['car'] / 1024:.0f} / {base['tvc'] / 1024:.0f} MB; target < {MAX_GROWTH_MB:g} MB")
    print(f"deadline misses {c['misses']}; bare process, same period and policy: {wake['over_period']:.0f} of "
          f"{wake['n']:.0f} wake-ups later than one period (late by p50 {wake['p50_us']:.0f} / p99 "
          f"{wake['p99_us']:.0f} / max {wake['max_us']:.0f} us); loop_misses_over_floor {over_floor:+.1f} "
          "(target <= 0)")
    print(f"round-trip latency p50 {lat['p50_us']:.0f} us, p99 {lat['p99_us']:.0f} us (target <= "
          f"{PERIOD_S * 1e6:.0f}), max {lat['max_us']:.0f} us; "
          f"CPU stolen by the hypervisor {result['cpu_steal_pct_mean']:.1f} % (max "
          f"{result['cpu_steal_pct_max_1s']:.0f} % in 1 s, {len(stolen_seconds)} s over 10 %); {near} of "
          f"{len(miss_times)} miss streaks within 1.5 s of such a second")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


def _render(from_json: Path, page: Path) -> int:
    """``--from-json FILE --docs PAGE``: the page's soak block rendered from FILE; nothing is run."""
    try:
        result = json.loads(from_json.read_text())
    except (OSError, ValueError) as exc:
        print(f"soak: error: --from-json {from_json}: cannot read it as JSON: {exc}", file=sys.stderr)
        return 2
    if not isinstance(result, dict) or "loop_misses_over_floor" not in result:
        print(f"soak: error: --from-json {from_json}: not a soak.json (no loop_misses_over_floor)", file=sys.stderr)
        return 2
    docs_page.write_soak_block(page, result)
    print(f"soak: {page}: figures of {from_json} written between its markers", file=sys.stderr)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the run (default 60)")
    ap.add_argument("--out", type=Path, default=None, help="directory for the summaries (default: a fresh temp dir)")
    ap.add_argument("--fifo", action="store_true", help="run all processes under SCHED_FIFO (chrt -f 20)")
    ap.add_argument("--trace", action="store_true", help="also stream the car's trace to OUT/car.csv (tvhil sim --out)")
    ap.add_argument("--docs", type=Path, default=None, metavar="PAGE.md",
                    help="write the figures into PAGE.md between its '<!-- tvhil soak: begin -->' and "
                         "'<!-- tvhil soak: end -->' lines (after the run)")
    ap.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                    help="with --docs: render FILE (an earlier run's soak.json) into the page; runs nothing")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    try:
        if a.from_json is not None:
            if a.docs is None:
                ap.error("--from-json needs --docs PAGE.md")
            return _render(a.from_json, a.docs)
        if a.docs is not None and not a.inside:  # before the run: a page without markers must not cost an hour
            docs_page.extract_block(docs_page.read_page(a.docs), docs_page.SOAK, str(a.docs))
    except TvhilError as exc:
        print(f"soak: error: {exc}", file=sys.stderr)
        return 2
    if a.minutes * 60 < SETTLE_S + 2 * SAMPLE_S:
        ap.error(f"--minutes must leave time after the first {SETTLE_S:.0f} s to measure memory growth (>= "
                 f"{(SETTLE_S + 2 * SAMPLE_S) / 60:.2f})")
    out = a.out or Path(tempfile.mkdtemp(prefix="tvhil-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    if a.inside:
        return inside(a.minutes, out, a.fifo, a.trace)
    if os.geteuid() != 0:
        print("soak: needs root for a private network namespace (unshare --net)", file=sys.stderr)
        return 2
    cmd = ["unshare", "--net", "sh", "-c", f"{SETUP} && exec \"$@\"", "sh",
           *(["chrt", "-f", "20"] if a.fifo else []), sys.executable, __file__, "--inside",
           "--minutes", str(a.minutes), "--out", str(out), *(["--fifo"] if a.fifo else []),
           *(["--trace"] if a.trace else [])]
    (out / "soak.json").unlink(missing_ok=True)  # a run that dies early must not leave an old run's figures behind
    status = subprocess.call(cmd, cwd=REPO)
    if a.docs is not None and (out / "soak.json").exists():  # pass or fail, the figures go into the page
        try:
            status = max(status, _render(out / "soak.json", a.docs))
        except TvhilError as exc:  # the page changed during the hour: the figures stay in soak.json
            print(f"soak: error: {exc} (the figures are in {out / 'soak.json'})", file=sys.stderr)
            status = max(status, 2)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
