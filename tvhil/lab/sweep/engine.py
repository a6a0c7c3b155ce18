"""Sweeps: every case of a SweepSpec simulated in lockstep batch mode on a process pool or Ray, with resumable,
deterministic results. Design notes: docs/design/lab.md."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import shutil
import sys
import threading
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence, TextIO

import numpy as np

from tvhil.lab.batch import simulate
from tvhil.lab.evaluate import Case, peak_sideslip_deg, trace_kpis
from sim.scenario import Scenario
from tvhil.lab.sweep.spec import (
    AXES, PASSIVE_SIDESLIP_DEG, CaseSpec, FaultSpec, NoiseSpec, SweepSpec, canonical_json, mu_min,
)
from tvhil.control.base import Controller, EqualSplit
from tvhil.control.config import ControllerConfig, load_controller_config
from tvhil.errors import ConfigError, TvhilError, UsageError
from tvhil.config.vehicle import VehicleParams, load_vehicle
from tvhil.signals import ControllerOutput, Mode, VehicleInputs
from tvhil.strict_json import dumps, finite_or_none

#: the batch control period, s (the CAN cycle)
CONTROL_DT_S = 0.01
RESULTS_LOG = "results.jsonl"
#: KPI keys of :func:`tvhil.lab.evaluate.trace_kpis` that are case labels, not KPIs
_LABEL_KEYS = {"case", "maneuver", "mu", "controller", "controller_mu", "controller_mu_given"}


# ------------------------------------------------------------------------------------------------- context
@dataclass(frozen=True)
class SweepContext:
    """What every case of a sweep shares (sent once to each worker): base vehicle and controller configuration,
    noise and fault models, and their fingerprint (part of every case id)."""

    vehicle: VehicleParams
    controller_config: ControllerConfig
    noise: NoiseSpec
    faults: FaultSpec
    knows_vehicle: bool
    fingerprint: str
    compare_passive: bool = False


@dataclass(frozen=True)
class CaseTask:
    """One unit of work: the case's id, effective parameters, draw and noise seed."""

    case_id: str
    params: dict[str, Any]
    draw: int
    seed: int


def build_context(spec: SweepSpec) -> SweepContext:
    """Load the base vehicle and controller configuration and fingerprint everything shared by the cases."""
    vehicle = load_vehicle(spec.vehicle_path)
    cfg = load_controller_config(spec.controller_config_path)
    faults = asdict(spec.faults)
    faults.pop("dropout")  # the effective dropout is a case parameter
    text = canonical_json({
        "vehicle": vehicle.to_dict(), "controller": cfg.raw, "noise": asdict(spec.noise), "faults": faults,
        "knows_vehicle": spec.controller_knows_vehicle, "control_dt_s": CONTROL_DT_S,
        **({"compare_passive": True} if spec.compare_passive else {}),
    })
    fp = hashlib.sha256(text.encode()).hexdigest()[:16]
    return SweepContext(vehicle, cfg, spec.noise, spec.faults, spec.controller_knows_vehicle, fp, spec.compare_passive)


def check_controllers(spec: SweepSpec, ctx: SweepContext, cases: Sequence[CaseSpec], limit: int = 32) -> None:
    """Build each distinct (controller, dotted keys) combination of the sweep once, up to ``limit`` of them, so a
    combination the controller rejects (e.g. weights breaking the allocator's priority rule) fails at once, naming
    the keys, instead of in every case.

    Raises:
        ConfigError: naming the spec, the controller and the dotted keys' values.
    """
    seen: set[str] = set()
    for c in cases:
        name = str(c.params["controller"])
        if name == "off":
            continue
        over = {k: v for k, v in c.params.items() if k not in AXES}
        key = canonical_json([name, over])
        if key in seen:
            continue
        seen.add(key)
        if len(seen) > limit:
            return
        try:
            cfg = ctx.controller_config.with_overrides(over) if over else ctx.controller_config
            make_case_controller(name, ctx.vehicle, cfg, 1.0)
        except TvhilError as exc:
            keys = ", ".join(f"{k} = {v!r}" for k, v in over.items())
            raise ConfigError(f"{spec.source}: controller '{name}'{' with ' + keys if keys else ''}: {exc}") from None


def tasks_for(cases: Iterable[CaseSpec]) -> list[CaseTask]:
    """Work items of ``cases`` (one per distinct id)."""
    seen: dict[str, CaseTask] = {}
    for c in cases:
        seen.setdefault(c.case_id, CaseTask(c.case_id, c.params, c.draw, c.seed))
    return list(seen.values())


# ------------------------------------------------------------------------------------------------- one case
def vary_vehicle(base: VehicleParams, mass: float = 1.0, yaw_inertia: float = 1.0, tyre_stiffness: float = 1.0,
                 cg_height: float = 1.0) -> VehicleParams:
    """``base`` with relative factors applied: ``mass`` scales mass and yaw inertia (same radius of gyration),
    ``yaw_inertia`` scales the inertia further, ``tyre_stiffness`` both axles' cornering stiffness (the linear
    model's C_alpha and the Magic Formula tyres' PKY1), ``cg_height`` the CG height."""
    if mass == 1.0 and yaw_inertia == 1.0 and tyre_stiffness == 1.0 and cg_height == 1.0:
        return base
    tyre = base.tyre
    if tyre_stiffness != 1.0 and tyre.model == "magic_formula":
        tyre = replace(tyre, front={**tyre.front, "PKY1": tyre.front.get("PKY1", 0.0) * tyre_stiffness},
                       rear={**tyre.rear, "PKY1": tyre.rear.get("PKY1", 0.0) * tyre_stiffness})
    return base.with_overrides(
        tyre=tyre,
        mass_kg=base.mass_kg * mass,
        yaw_inertia_kgm2=base.yaw_inertia_kgm2 * mass * yaw_inertia,
        c_alpha_front_npr=base.c_alpha_front_npr * tyre_stiffness,
        c_alpha_rear_npr=base.c_alpha_rear_npr * tyre_stiffness,
        cg_height_m=base.cg_height_m * cg_height,
    )


def make_case_controller(name: str, params: VehicleParams, config: ControllerConfig, mu: float | None) -> Controller:
    """A fresh controller ``name`` (off | lqr | mpc) for ``params`` with ``config`` and the prior friction ``mu``
    (None: the configuration's; the controller estimates the road's), run
    every :data:`CONTROL_DT_S` (as :func:`tvhil.control.factory.make_controller`, but from a configuration object
    so dotted keys can be laid over it)."""
    if name == "off":
        return EqualSplit(params)
    if name == "lqr":
        from tvhil.control.controller import TorqueVectoringController

        return TorqueVectoringController(params, config, mu=mu, dt_s=CONTROL_DT_S)
    if name == "mpc":
        from tvhil.control.mpc import MpcController

        return MpcController(params, config, mu=mu, dt_s=CONTROL_DT_S)
    raise UsageError(f"unknown controller {name!r}")


class SensorFaults:
    """A controller behind seeded sensor noise and input dropouts (the batch-mode stand-in for a noisy car and a
    lossy bus); implements the controller interface.

    Each control cycle draws 9 standard normals (yaw rate, a_y, a_x, steering-wheel angle, speed, 4 wheel speeds)
    and one uniform number from two PCG64 streams spawned from ``seed``, whether or not they are used, so the noise
    of draw d does not change when a sigma or the dropout rate changes. Noise sigmas: :class:`NoiseSpec` times
    ``noise_scale``. Dropouts: an idle cycle inside the fault window starts a burst of ``burst_cycles`` dropped
    cycles with probability q = f / (L - f (L - 1)) (f the dropout fraction, L the burst length), so the long-run
    fraction of dropped cycles is f. A dropped cycle reaches the controller as the last delivered inputs, time
    stamp updated, ``valid=False`` (what :class:`~tvhil.node.carstate.CarState` hands over when frames are missing),
    or in ``hold`` mode repeats the last command for the first ``hold_cycles`` dropped cycles in a row.
    """

    _BLOCK = 256

    def __init__(self, inner: Controller, noise: NoiseSpec, noise_scale: float, faults: FaultSpec, dropout: float,
                 seed: int) -> None:
        self.inner = inner
        self.name = inner.name
        kph = 1.0 / 3.6
        sig = [math.radians(noise.yaw_rate_degps), noise.ay_mps2, noise.ax_mps2, math.radians(noise.steer_wheel_deg),
               noise.speed_kph * kph] + [noise.wheel_speed_kph * kph] * 4
        self._sigma = np.asarray(sig, dtype=np.float64) * noise_scale
        self.faults = faults
        burst = faults.burst_cycles
        self._q = dropout / (burst - dropout * (burst - 1)) if dropout > 0 else 0.0
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        """Reset the controller and restart both random streams from the seed."""
        self.inner.reset()
        ss_noise, ss_drop = np.random.SeedSequence(self.seed).spawn(2)
        self._noise_rng = np.random.Generator(np.random.PCG64(ss_noise))
        self._drop_rng = np.random.Generator(np.random.PCG64(ss_drop))
        self._z: list[list[float]] = []
        self._u: list[float] = []
        self._i = 0
        self._burst_left = 0
        self._consecutive = 0
        self._last_inputs: VehicleInputs | None = None
        self._last_out: ControllerOutput | None = None
        self.cycles = 0
        self.dropped = 0

    def _draw(self) -> tuple[list[float], float]:
        if self._i >= len(self._u):
            self._z = (self._noise_rng.standard_normal((self._BLOCK, 9)) * self._sigma).tolist()
            self._u = self._drop_rng.random(self._BLOCK).tolist()
            self._i = 0
        i = self._i
        self._i += 1
        return self._z[i], self._u[i]

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        """Corrupt ``inputs`` (SI units) and run the controller (or hold its last command)."""
        z, u = self._draw()
        self.cycles += 1
        f = self.faults
        if self._burst_left == 0 and self._q > 0 and f.start_s <= inputs.t_s < f.end_s and u < self._q:
            self._burst_left = f.burst_cycles
        if self._burst_left > 0:
            self._burst_left -= 1
            self.dropped += 1
            self._consecutive += 1
            last = self._last_out
            if f.mode == "hold" and self._consecutive <= f.hold_cycles and last is not None:
                out = ControllerOutput(last.torque_rl_nm, last.torque_rr_nm, replace(last.status, solver_status=5))
            else:
                prev = self._last_inputs
                stale = replace(prev, t_s=inputs.t_s, valid=False) if prev is not None else VehicleInputs(t_s=inputs.t_s, valid=False)
                out = self.inner.step(stale)
        else:
            self._consecutive = 0
            ws = inputs.wheel_speeds_mps
            noisy = VehicleInputs(
                t_s=inputs.t_s,
                steer_wheel_rad=inputs.steer_wheel_rad + z[3],
                steer_wheel_rate_radps=inputs.steer_wheel_rate_radps,
                vx_mps=inputs.vx_mps + z[4],
                wheel_speeds_mps=(ws[0] + z[5], ws[1] + z[6], ws[2] + z[7], ws[3] + z[8]),
                yaw_rate_rps=inputs.yaw_rate_rps + z[0],
                ax_mps2=inputs.ax_mps2 + z[2],
                ay_mps2=inputs.ay_mps2 + z[1],
                torque_sum_nm=inputs.torque_sum_nm,
                tv_enable=inputs.tv_enable,
                valid=inputs.valid,
            )
            self._last_inputs = noisy
            out = self.inner.step(noisy)
        self._last_out = out
        return out


def flatten_kpis(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested KPI tables joined by dots, values as plain bool / int / float (numpy scalars converted)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if prefix == "" and k in _LABEL_KEYS:
            continue
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten_kpis(v, f"{name}."))
        elif isinstance(v, (bool, np.bool_)):
            out[name] = bool(v)
        elif isinstance(v, (int, np.integer)):
            out[name] = int(v)
        elif isinstance(v, (float, np.floating)):
            out[name] = float(v)
    return out


#: the case parameters the passive comparison run depends on (car, maneuver, road, air, duration): not the
#: controller, its friction prior and dotted keys, the noise, the dropouts or the seed
_PASSIVE_KEYS = ("mass", "yaw_inertia", "tyre_stiffness", "cg_height", "maneuver", "speed_kph", "mu", "grade_pct",
                 "wind_mps", "duration_s")


def passive_key(params: Mapping[str, Any]) -> str:
    """What identifies a case's passive comparison run (:func:`simulate_case`): cases with the same key share it."""
    return canonical_json([params[k] for k in _PASSIVE_KEYS])


def simulate_case(ctx: SweepContext, params: Mapping[str, Any], seed: int,
                  passive_runs: dict[str, float] | None = None) -> dict[str, Any]:
    """Run one case and return its KPIs (flat; see :data:`tvhil.lab.sweep.spec.KPIS`).

    ``passive_runs``: peak sideslip angles of passive comparison runs already made, by :func:`passive_key` (this
    case's is looked up there and added when made here)."""
    p = params
    plant = vary_vehicle(ctx.vehicle, p["mass"], p["yaw_inertia"], p["tyre_stiffness"], p["cg_height"])
    ctrl_params = plant if ctx.knows_vehicle else ctx.vehicle
    mu = p["mu"] if isinstance(p["mu"], str) else repr(float(p["mu"]))
    sc = Scenario.from_options(plant, p["maneuver"], float(p["speed_kph"]), mu=mu, grade_pct=repr(float(p["grade_pct"])),
                               wind_mps=repr(float(p["wind_mps"])), duration_s=p["duration_s"])
    overrides = {k: v for k, v in p.items() if k not in AXES}
    cfg = ctx.controller_config.with_overrides(overrides) if overrides else ctx.controller_config
    ctrl_mu = None if p["controller_mu"] is None else float(p["controller_mu"])
    ctrl: Controller = make_case_controller(p["controller"], ctrl_params, cfg, ctrl_mu)
    wrapper: SensorFaults | None = None
    dropout = float(p["dropout"])
    if (ctx.noise.any and p["noise_scale"] > 0) or dropout > 0:
        wrapper = SensorFaults(ctrl, ctx.noise, float(p["noise_scale"]), ctx.faults, dropout, seed)
        ctrl = wrapper
    res = simulate(plant, sc.maneuver, sc.speed_mps, ctrl, mu=sc.mu, grade=sc.grade, wind=sc.wind,
                   control_dt_s=CONTROL_DT_S, sensor_seed=seed)
    tr = res.trace
    kpis = flatten_kpis(trace_kpis(ctrl_params, Case(p["maneuver"], mu_min(p["mu"]), p["controller"], float(p["speed_kph"]),
                                                       ctrl_mu),
                                   tr, res.maneuver))
    kpis["peak_yaw_moment_nm"] = float(np.max(np.abs(tr["mz_rear_nm"]))) if len(tr) else math.nan
    kpis["degraded_fraction"] = float(np.mean(tr["mode"] == float(Mode.DEGRADED))) if len(tr) else math.nan
    kpis["dropout_fraction"] = wrapper.dropped / wrapper.cycles if wrapper is not None and wrapper.cycles else 0.0
    if ctx.compare_passive:
        beta = kpis["peak_sideslip_deg"]
        key = passive_key(p)
        if p["controller"] == "off":
            passive = beta
        elif passive_runs is not None and key in passive_runs:
            passive = passive_runs[key]
        else:
            passive = passive_peak_sideslip_deg(plant, sc)
            if passive_runs is not None:
                passive_runs[key] = passive
        kpis["passive.peak_sideslip_deg"] = passive
        kpis["sideslip_vs_passive_ok"] = bool(not passive > PASSIVE_SIDESLIP_DEG or beta <= passive)
    return kpis


def passive_peak_sideslip_deg(plant: VehicleParams, sc: Scenario) -> float:
    """Peak sideslip angle of the passive car (the equal split) on the scenario, deg (NaN without a trace).

    The car's sensors are left out: the equal split reads only the driver's T_sum, which the sensors pass through
    unchanged, so the run (and its result) is the same with them, for any sensor seed."""
    car = plant.with_overrides(sensors=None)
    tr = simulate(car, sc.maneuver, sc.speed_mps, EqualSplit(car), mu=sc.mu, grade=sc.grade, wind=sc.wind,
                  control_dt_s=CONTROL_DT_S).trace
    return peak_sideslip_deg(tr) if len(tr) else math.nan


def run_task(ctx: SweepContext, task: CaseTask, passive_runs: dict[str, float] | None = None) -> dict[str, Any]:
    """Run one case; its record for the results log (a failing case records its error instead of KPIs).
    ``passive_runs``: as :func:`simulate_case`."""
    t0 = time.perf_counter()
    error: str | None = None
    kpis: dict[str, Any] = {}
    try:
        kpis = simulate_case(ctx, task.params, task.seed, passive_runs)
    except Exception as exc:  # a case that fails is a result (recorded, reported, fails the sweep), not a crash
        error = f"{type(exc).__name__}: {exc}"
    return {
        "case_id": task.case_id, "draw": task.draw, "seed": task.seed, "params": dict(task.params), "kpis": kpis,
        "error": error, "wall_s": time.perf_counter() - t0,
    }


# ------------------------------------------------------------------------------------------------- results log
class ResultStore:
    """The append-only results log (JSON lines, one per finished case; a line that is not a record (torn by an
    interrupted run, not UTF-8, not JSON) is ignored and counted in :attr:`ignored_lines`: its case runs again).

    Raises:
        UsageError: the log is a folder or cannot be read (naming it).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.records: dict[str, dict[str, Any]] = {}
        self._fh: TextIO | None = None
        self.ignored_lines = 0
        if path.is_dir():
            raise UsageError(f"{path}: is a folder, not the sweep's results log (remove it, or use another --out)")
        if path.exists():
            try:
                with open(path, "rb") as fh:
                    for line in fh:
                        try:
                            rec = json.loads(line.decode("utf-8"))
                            self.records[str(rec["case_id"])] = rec
                        except (ValueError, KeyError, TypeError):  # UnicodeDecodeError is a ValueError
                            self.ignored_lines += 1
            except OSError as exc:
                raise UsageError(f"{path}: cannot read the sweep's results log: {exc.strerror}") from None

    def append(self, record: dict[str, Any]) -> None:
        """Store ``record`` and append it to the log at once (flushed), as strict JSON: a NaN or infinite KPI is
        null (None), in the log and in memory alike (a resumed case reads back what a fresh one holds)."""
        record = finite_or_none(record)
        if self._fh is None:
            torn = False
            if self.path.exists() and self.path.stat().st_size:
                with open(self.path, "rb") as fh:
                    fh.seek(-1, os.SEEK_END)
                    torn = fh.read(1) != b"\n"
            self._fh = open(self.path, "a", encoding="utf-8")
            if torn:  # an interrupted run left half a line: end it so the next record starts on its own
                self._fh.write("\n")
        self._fh.write(dumps(record, sort_keys=True) + "\n")
        self._fh.flush()
        self.records[str(record["case_id"])] = record

    def close(self) -> None:
        """Close the log file."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


# ------------------------------------------------------------------------------------------------- backends
@dataclass
class BackendStats:
    """How a batch of cases ran: backend name, workers (CPU slots), start-up and execution wall time, s."""

    backend: str
    workers: int
    startup_s: float = 0.0
    run_s: float = 0.0


_WORKER_CTX: SweepContext | None = None


#: simulated time of each run of :func:`warm_up`, s
WARM_UP_S = 5 * CONTROL_DT_S


def warm_up_tasks(tasks: Sequence[CaseTask]) -> list[CaseTask]:
    """The first task of each controller in ``tasks``: what :func:`warm_up` runs."""
    first: dict[str, CaseTask] = {}
    for t in tasks:
        first.setdefault(str(t.params["controller"]), t)
    return list(first.values())


def warm_up(ctx: SweepContext, tasks: Sequence[CaseTask]) -> None:
    """Pay a worker process's one-time costs before its cases are timed: the controller modules imported on first
    use, numba loading each compiled kernel from its cache on the kernel's first call, a controller's first
    construction. Runs the first :data:`WARM_UP_S` of each of ``tasks`` (with its comparison run, if any) and
    discards the results: a case is a pure function of its parameters and seed, so this changes no result. A
    failure here is ignored (the case fails again, and is reported, when it runs)."""
    for t in tasks:
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                simulate_case(ctx, {**t.params, "duration_s": WARM_UP_S}, t.seed)
        except Exception:
            pass


def _init_worker(ctx: SweepContext, warm: Sequence[CaseTask] = (), ready: Any = None) -> None:
    global _WORKER_CTX
    _WORKER_CTX = ctx
    warm_up(ctx, warm)
    if ready is not None:  # a barrier of all the pool's workers: none takes a task before all have warmed up
        try:
            ready.wait(timeout=600.0)
        except threading.BrokenBarrierError:
            pass


def _ping() -> int:
    return os.getpid()


#: at most this many cases share one unit of work (:func:`task_groups`)
MAX_GROUP = 4


def task_groups(tasks: Sequence[CaseTask], ctx: SweepContext, workers: int) -> list[list[CaseTask]]:
    """The units of work a backend hands out, each run by :func:`run_group`: with ``compare_passive``, cases that
    share a passive comparison run (:func:`passive_key`) together, up to :data:`MAX_GROUP` of them and fewer when
    there are not 4 units per worker otherwise, in the order of their first case; else one case each."""
    size = min(MAX_GROUP, len(tasks) // (4 * max(workers, 1))) if ctx.compare_passive else 1
    if size <= 1:
        return [[t] for t in tasks]
    by_key: dict[str, list[CaseTask]] = {}
    out: list[list[CaseTask]] = []
    for t in tasks:
        key = passive_key(t.params)
        group = by_key.get(key)
        if group is None or len(group) == size:
            group = by_key[key] = []
            out.append(group)
        group.append(t)
    return out


def run_group(ctx: SweepContext, group: Sequence[CaseTask],
              on_record: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run the cases of ``group`` in order (sharing their passive comparison runs); their records, each also
    handed to ``on_record`` as it is made."""
    passive: dict[str, float] = {}
    records = []
    for t in group:
        rec = run_task(ctx, t, passive)
        if on_record is not None:
            on_record(rec)
        records.append(rec)
    return records


def _pool_group(group: list[CaseTask]) -> list[dict[str, Any]]:
    assert _WORKER_CTX is not None, "worker not initialised"
    return run_group(_WORKER_CTX, group)


def run_serial(tasks: Sequence[CaseTask], ctx: SweepContext, on_record: Callable[[dict[str, Any]], None]) -> BackendStats:
    """Every case in this process, in order."""
    t0 = time.perf_counter()
    for group in task_groups(tasks, ctx, 1):
        run_group(ctx, group, on_record)
    return BackendStats("serial", 1, 0.0, time.perf_counter() - t0)


def run_local(tasks: Sequence[CaseTask], ctx: SweepContext, jobs: int,
              on_record: Callable[[dict[str, Any]], None]) -> BackendStats:
    """A pool of ``jobs`` spawned worker processes (``jobs`` = 1: in this process)."""
    if jobs <= 1 or len(tasks) <= 1:
        return run_serial(tasks, ctx, on_record)
    t0 = time.perf_counter()
    workers = min(jobs, len(tasks))
    mp = multiprocessing.get_context("spawn")
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp, initializer=_init_worker,
                             initargs=(ctx, warm_up_tasks(tasks), mp.Barrier(workers)))
    ok = False
    try:
        # start the workers and let them warm up (warm_up): start-up is timed apart
        for ping in [ex.submit(_ping) for _ in range(workers)]:
            ping.result()
        startup = time.perf_counter() - t0
        t0 = time.perf_counter()
        pending: set[Future[list[dict[str, Any]]]] = {ex.submit(_pool_group, g)
                                                      for g in task_groups(tasks, ctx, workers)}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                for rec in f.result():
                    on_record(rec)
        ok = True
    finally:
        ex.shutdown(wait=ok, cancel_futures=True)
    return BackendStats("local", workers, startup, time.perf_counter() - t0)


def _ray_group(ctx: SweepContext, group: list[CaseTask]) -> list[dict[str, Any]]:
    return run_group(ctx, group)


_RAY_WARMED = False


def _ray_warm_up(ctx: SweepContext, tasks: Sequence[CaseTask]) -> int:
    """:func:`warm_up` once per Ray worker process; its process id."""
    global _RAY_WARMED
    if not _RAY_WARMED:
        warm_up(ctx, tasks)
        _RAY_WARMED = True
    return os.getpid()


def ray_private_env(local: bool) -> None:
    """Environment that keeps Ray on this machine: usage statistics off (and their prompt); for a ``local``
    instance also Ray's single-machine mode, in which every Ray server (GCS, raylet, workers, runtime-env agent)
    listens on 127.0.0.1 only (Ray otherwise replaces 127.0.0.1 by the machine's address and listens on every
    interface)."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    os.environ["RAY_USAGE_STATS_PROMPT_ENABLED"] = "0"
    if local:
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        consts = sys.modules.get("ray._private.ray_constants")
        if consts is not None:  # Ray imported before: the switch is read at import time
            setattr(consts, "ENABLE_RAY_CLUSTER", False)


def start_local_ray(num_cpus: int) -> None:
    """Start a private Ray instance in this process: ``num_cpus`` CPUs, bound to 127.0.0.1, no dashboard, usage
    statistics off, a 256 MiB object store, worker output not forwarded.

    Raises:
        UsageError: when Ray is not installed or does not start.
    """
    ray_private_env(local=True)
    try:
        import ray
    except ImportError:
        raise UsageError("--ray needs Ray: pip install 'tvhil[ray]'") from None
    try:
        ray.init(num_cpus=max(1, num_cpus), include_dashboard=False, _node_ip_address="127.0.0.1",
                 object_store_memory=256 * 1024 * 1024, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # one line, not a traceback
        raise UsageError(f"--ray local: cannot start Ray: {exc}") from None


def run_ray(tasks: Sequence[CaseTask], ctx: SweepContext, address: str | None, jobs: int,
            on_record: Callable[[dict[str, Any]], None]) -> BackendStats:
    """The cases as Ray tasks (one CPU each).

    ``address`` None or ``"local"``: a private Ray instance on this machine with ``jobs`` CPUs, bound to
    127.0.0.1, no dashboard, usage statistics off, shut down afterwards. Anything else (``auto``, ``HOST:PORT``,
    ``ray://HOST:10001``) connects to that cluster (whose nodes need tvhil installed). When Ray is already
    initialised in this process (a test, a notebook), that session is used and left running.
    """
    local = address in (None, "", "local")
    try:
        import ray
    except ImportError:
        raise UsageError("--ray needs Ray: pip install 'tvhil[ray]'") from None
    t0 = time.perf_counter()
    own = False
    if not ray.is_initialized():
        if local:
            start_local_ray(jobs)
        else:
            ray_private_env(local=False)
            try:
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            except Exception as exc:  # connection refused, bad address, ...: one line, not a traceback
                raise UsageError(f"--ray {address}: cannot reach the Ray cluster: {exc}") from None
        own = True
    try:
        workers = int(ray.cluster_resources().get("CPU", 1))
        ctx_ref = ray.put(ctx)
        # one warm-up per CPU slot, all at once (so on as many worker processes): start-up, timed apart
        warm = ray.remote(num_cpus=1)(_ray_warm_up)
        ray.get([warm.remote(ctx_ref, warm_up_tasks(tasks)) for _ in range(workers)])
        startup = time.perf_counter() - t0
        t1 = time.perf_counter()
        remote = ray.remote(num_cpus=1)(_ray_group)
        pending = [remote.remote(ctx_ref, g) for g in task_groups(tasks, ctx, workers)]
        while pending:
            done, pending = ray.wait(pending, num_returns=min(len(pending), 8), timeout=0.5)
            for ref in done:
                for rec in ray.get(ref):
                    on_record(rec)
        run_s = time.perf_counter() - t1
    finally:
        if own:
            ray.shutdown()
    return BackendStats("ray", workers, startup, run_s)


# ------------------------------------------------------------------------------------------------- progress
class Progress:
    """A one-line progress bar on stderr (only when stderr is a terminal, unless forced)."""

    def __init__(self, total: int, done: int = 0, enabled: bool | None = None, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.total = total
        self.start_done = done
        self.done = done
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, n: int = 1) -> None:
        """``n`` more cases finished."""
        self.done += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.2 and self.done < self.total:
            return
        self._last = now
        el = now - self.t0
        new = self.done - self.start_done
        rate = new / el if el > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else math.inf
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        eta = f"{int(left // 60)}m{int(left % 60):02d}s" if math.isfinite(left) else "?"
        self.stream.write(f"\rsweep [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                          f"{rate:.2f} cases/s ETA {eta} ")
        self.stream.flush()

    def close(self) -> None:
        """End the line."""
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------------------------------------------- the sweep
@dataclass
class SweepOutcome:
    """A finished sweep: its cases and records, what ran, the gate results and the files written."""

    spec: SweepSpec
    out_dir: Path
    cases: list[CaseSpec]
    records: dict[str, dict[str, Any]]
    n_run: int
    n_resumed: int
    stats: BackendStats
    wall_s: float
    failures: list[tuple[CaseSpec, list[str]]] = field(default_factory=list)
    errors: list[CaseSpec] = field(default_factory=list)
    gated: int = 0
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """No gate failed and no case raised."""
        return not self.failures and not self.errors

    @property
    def cases_per_s(self) -> float:
        """Cases run per second of execution (start-up excluded); NaN when nothing ran."""
        return self.n_run / self.stats.run_s if self.n_run and self.stats.run_s > 0 else math.nan

    def summary_line(self) -> str:
        """One line: cases, resumed, time, throughput, gates."""
        s = self.stats
        rate = self.cases_per_s
        thr = (f"{rate:.2f} cases/s, {rate / max(s.workers, 1):.2f} cases/s/core ({s.workers} {s.backend} "
               f"worker{'s' if s.workers != 1 else ''})") if math.isfinite(rate) else "nothing to run"
        start = f", start-up {s.startup_s:.1f} s" if s.startup_s else ""
        if self.gated:
            npass = self.gated - len(self.failures)
            gates = f"gates: {npass}/{self.gated} gated cases pass ({100.0 * npass / self.gated:.1f} %)"
        else:
            gates = "gates: none apply"
        errs = f", {len(self.errors)} case errors" if self.errors else ""
        return (f"sweep {self.spec.name}: {len(self.cases)} cases ({self.n_run} run, {self.n_resumed} resumed) in "
                f"{self.wall_s:.1f} s{start}; {thr}; {gates}{errs}; results: {self.out_dir / 'results.csv'}")


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    jobs: int | None = None,
    ray_address: str | None = None,
    use_ray: bool = False,
    fresh: bool = False,
    progress: bool | None = None,
    plots: bool = True,
) -> SweepOutcome:
    """Run every unfinished case of ``spec`` and write the results table and report into ``out_dir``.

    Args:
        jobs: worker processes (local) or CPUs of a private Ray instance; default: every core.
        use_ray: run the cases as Ray tasks (``ray_address`` as in :func:`run_ray`).
        fresh: discard the results log of an earlier run in ``out_dir`` first.
        progress: progress bar on stderr (None: when stderr is a terminal).
        plots: draw the report's PNG plots (when matplotlib is importable).
    """
    from tvhil.lab.sweep.report import write_outputs

    t0 = time.perf_counter()
    jobs = jobs or os.cpu_count() or 1
    try:
        out_dir.mkdir(exist_ok=True)  # the last component only, as every output: its parent must exist
    except OSError as exc:
        raise UsageError(f"--out {out_dir}: cannot create: {exc.strerror}") from None
    ctx = build_context(spec)
    cases = spec.cases(ctx.fingerprint)
    log = out_dir / RESULTS_LOG
    if fresh and log.is_file():
        log.unlink()
    store = ResultStore(log)
    tasks = tasks_for(c for c in cases if c.case_id not in store.records)
    todo = {t.case_id for t in tasks}
    check_controllers(spec, ctx, [c for c in cases if c.case_id in todo])
    n_unique = len({c.case_id for c in cases})
    bar = Progress(n_unique, n_unique - len(tasks), progress)

    def on_record(rec: dict[str, Any]) -> None:
        store.append(rec)
        bar.update()

    try:
        if not tasks:
            stats = BackendStats("ray" if use_ray else ("local" if jobs > 1 else "serial"), 0)
        elif use_ray:
            stats = run_ray(tasks, ctx, ray_address, jobs, on_record)
        else:
            stats = run_local(tasks, ctx, jobs, on_record)
    finally:
        bar.close()
        store.close()
    outcome = SweepOutcome(spec, out_dir, cases, store.records, len(tasks), n_unique - len(tasks), stats, 0.0)
    if store.ignored_lines:
        outcome.notes.append(f"{log}: {store.ignored_lines} line(s) that are not a result record (torn, not UTF-8 "
                             "or not JSON) were ignored (a case without a record ran again)")
    if Path(spec.source).is_file():
        try:
            shutil.copyfile(spec.source, out_dir / "spec.toml")
        except shutil.SameFileError:
            pass
    write_outputs(outcome, plots=plots)
    outcome.wall_s = time.perf_counter() - t0
    return outcome
