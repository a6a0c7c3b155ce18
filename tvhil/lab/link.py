"""Both nodes in one process on python-can's `virtual` bus: the zero-set-up HIL loop (`tvhil demo`, tests).
Design notes: docs/design/lab.md."""

from __future__ import annotations

import itertools
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tvhil.lab.attacker import Attack, AttackedPort, BusAttacker
from sim.scenario import Scenario
from sim.vehicle import SimulatedVehicle
from sim.vehicle_node import VehicleNode
from tvhil.node.clock import LogicalClock, WallClock
from tvhil.can.codec import Codec
from tvhil.control.base import Controller
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.can.faults import FaultPlan, FaultyPort
from tvhil.telemetry.sink import NullSink, RestampSink, TelemetrySink
from tvhil.can.transport import BusConfig, Port, PortLike, open_bus

_channels = itertools.count()


@dataclass
class LinkRun:
    """A finished in-process run: both nodes (with their reports) and the simulated car (with its trace)."""

    vehicle: VehicleNode
    controller: ControllerNode
    car: SimulatedVehicle
    attacker: BusAttacker | None = None


def run_in_process(
    scenario: Scenario,
    controller: Controller,
    *,
    lockstep: bool = True,
    period_s: float = 0.01,
    log_path: Path | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    controller_max_cycles: int | None = None,
    controller_crashes: bool = False,
    command_timeout_s: float = 2.0,
    node_config: NodeConfig | None = None,
    vehicle_faults: FaultPlan | None = None,
    controller_faults: FaultPlan | None = None,
    sink: TelemetrySink | None = None,
    attack: Attack | None = None,
) -> LinkRun:
    """Run ``scenario`` with ``controller`` over a private virtual bus; ``log_path`` logs the car's frames.

    ``vehicle_faults`` / ``controller_faults`` inject faults on the car's sensor frames / the controller's
    commands (:mod:`tvhil.can.faults`, on each node's clock). ``controller_max_cycles`` stops the controller node after that many cycles, with its zero-M_z final command,
    or without it when ``controller_crashes`` (a silent controller, for tests). ``sink`` takes both nodes'
    telemetry (the caller closes it); the controller's signals are stamped with the car's simulated time.
    ``attack``: a third node on the bus answers every genuine torque command with its own frame
    (:mod:`tvhil.lab.attacker`).
    """
    params = scenario.params
    channel = f"tvhil-{os.getpid()}-{next(_channels)}"
    car = scenario.vehicle(control_dt_s=period_s)
    port_v = open_bus(BusConfig("virtual", channel), log_path=log_path)
    port_c = open_bus(BusConfig("virtual", channel))
    cfg = node_config or NodeConfig(period_s=period_s, lockstep=lockstep)
    clock_c = LogicalClock() if lockstep else WallClock()
    clock_v = LogicalClock() if lockstep else WallClock()
    codec_c, codec_v = Codec(), Codec()
    bus_c: PortLike = port_c
    bus_v: Port | FaultyPort = port_v
    if controller_faults:
        bus_c = FaultyPort(port_c, controller_faults, codec_c, clock_c.now, period_s)
    if vehicle_faults:
        bus_v = FaultyPort(port_v, vehicle_faults, codec_v, clock_v.now, period_s)
    attacker = None
    if attack is not None:
        attacker = BusAttacker(open_bus(BusConfig("virtual", channel)), attack)
        bus_c = AttackedPort(bus_c, attacker)
    sink = sink or NullSink()
    csink = sink if isinstance(sink, NullSink) else RestampSink(sink, lambda: car.t_s)
    cnode = ControllerNode(bus_c, codec_c, controller, params, clock_c, sink=csink, config=cfg)
    done = threading.Event()
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            cnode.run(lambda: done.is_set() or should_stop(), max_cycles=controller_max_cycles,
                      final_command=not controller_crashes)
        except BaseException as exc:  # re-raised in the caller's thread
            errors.append(exc)

    th = threading.Thread(target=serve, name="tvhil-controller", daemon=True)
    th.start()
    vnode = VehicleNode(
        bus_v, codec_v, car, clock_v, lockstep=lockstep, command_timeout_s=command_timeout_s,
        sink=sink,
    )
    try:
        vnode.run(should_stop)
    finally:
        done.set()
        th.join(timeout=5.0)
        port_v.close()
        port_c.close()
        if attacker is not None:
            attacker.port.close()
    if errors:
        raise errors[0]
    return LinkRun(vnode, cnode, car, attacker)
