"""Seeded, deterministic fault injection on a node's send path (a Port wrapper), configured per message.
Design notes: docs/design/can.md."""

from __future__ import annotations

import functools
import math
import random
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Callable

from tvhil.can.codec import Codec
from tvhil.errors import BusError, ConfigError, UsageError
from tvhil.tomlconf import Section, load_toml
from tvhil.can.transport import Frame, PortLike, PortWrapper


class FaultKind(str, Enum):
    """What a rule does to a matching frame."""

    DROP = "drop"
    DELAY = "delay"
    DUPLICATE = "duplicate"
    REORDER = "reorder"
    CORRUPT = "corrupt"
    FREEZE = "freeze"
    STALE_COUNTER = "stale_counter"
    WRONG_LENGTH = "wrong_length"
    OUT_OF_RANGE = "out_of_range"
    BABBLE = "babble"
    SILENT = "silent"
    BUS_GONE = "bus_gone"


#: kinds that act on the node as a whole (no message needed)
NODE_KINDS = frozenset({FaultKind.BABBLE, FaultKind.SILENT, FaultKind.BUS_GONE})


@dataclass(frozen=True)
class FaultRule:
    """One fault: ``kind`` on frames of ``message`` (DBC name; None = every frame) while ``start_s <= t < end_s``,
    each matching frame hit with ``probability``.

    Attributes:
        delay_cycles: periods a delayed frame is held.
        bits: bits flipped by ``corrupt``.
        babble_frames: frames of ID 0x000 sent with every frame by ``babble``.
        receive: ``bus_gone`` also fails receiving (False: only sending fails).
        node: which node's send path: ``car`` or ``tvc`` (default: the message's sender, ``car`` for node-wide
            kinds).
    """

    kind: FaultKind
    message: str | None = None
    probability: float = 1.0
    start_s: float = 0.0
    end_s: float = math.inf
    delay_cycles: int = 1
    bits: int = 1
    babble_frames: int = 10
    receive: bool = True
    node: str = "car"

    def active(self, t_s: float) -> bool:
        """Inside the time window."""
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True)
class FaultPlan:
    """Rules and the seed."""

    rules: tuple[FaultRule, ...] = ()
    seed: int = 0

    def __bool__(self) -> bool:
        return bool(self.rules)


def parse_rule(text: str) -> FaultRule:
    """``KIND[:MESSAGE][,key=value...]``, e.g. ``drop:VEH_STEERING,start=1.0,end=1.05`` or ``silent,start=2``."""
    head, *opts = text.split(",")
    kind_s, _, msg = head.partition(":")
    data: dict[str, Any] = {"kind": kind_s.strip()}
    if msg:
        data["message"] = msg.strip()
    names = {"p": "probability", "start": "start_s", "end": "end_s", "delay": "delay_cycles", "bits": "bits",
             "frames": "babble_frames"}
    for o in opts:
        k, eq, v = o.partition("=")
        if not eq:
            raise UsageError(f"--fault {text!r}: expected key=value, got {o!r}")
        key = names.get(k.strip(), k.strip())
        if key == "node":
            data[key] = v.strip()
            continue
        if key == "receive":
            data[key] = v.strip().lower() in ("1", "true", "yes")
            continue
        try:
            data[key] = int(v) if key in ("delay_cycles", "bits", "babble_frames") else float(v)
        except ValueError:
            raise UsageError(f"--fault {text!r}: {k} must be a number, got {v!r}") from None
    return _rule_from(Section(data, f"--fault {text!r}"))


@functools.cache
def _dbc_message_names() -> tuple[str, ...]:
    """The names of tvhil's DBC messages, sorted (a rule's ``message`` must be one of them)."""
    from tvhil.can.codec import read_message_info

    return tuple(sorted(i.name for i in read_message_info()))


def _rule_from(sec: Section) -> FaultRule:
    kind_s = sec.string("kind", choices=tuple(k.value for k in FaultKind))
    kind = FaultKind(kind_s)
    message = sec.string("message", default="") or None
    if message is None and kind not in NODE_KINDS:
        raise ConfigError(f"{sec._where}: fault kind '{kind_s}' needs a 'message'")  # noqa: SLF001
    if message is not None:
        known = _dbc_message_names()
        if message not in known:
            raise ConfigError(f"{sec._where}: unknown message '{message}' (the DBC's: {', '.join(known)})")  # noqa: SLF001
    rule = FaultRule(
        kind=kind,
        message=message,
        probability=sec.number("probability", default=1.0, ge=0.0, le=1.0),
        start_s=sec.number("start_s", default=0.0, ge=0.0),
        end_s=sec.number("end_s", default=1e12, gt=0.0),
        delay_cycles=sec.integer("delay_cycles", default=1, ge=1, le=1000),
        bits=sec.integer("bits", default=1, ge=1, le=64),
        babble_frames=sec.integer("babble_frames", default=10, ge=1, le=1000),
        receive=sec.boolean("receive", default=True),
        node=sec.string("node", default="tvc" if (message or "").startswith("TVC_") else "car", choices=("car", "tvc")),
    )
    sec.finish()
    if rule.end_s <= rule.start_s:
        raise ConfigError(f"{sec._where}: 'end_s' must be after 'start_s'")  # noqa: SLF001
    return rule


def load_fault_plan(path: Path, extra: list[str] | None = None, seed: int | None = None) -> FaultPlan:
    """A plan from TOML (``seed = N`` and ``[[fault]]`` tables with the :class:`FaultRule` fields)."""
    data = load_toml(path)
    root = Section(data, str(path))
    s = root.integer("seed", default=0)
    tables = root.raw("fault") or []
    if not isinstance(tables, list):
        raise ConfigError(f"{path}: 'fault' must be an array of tables ([[fault]])")
    rules = [_rule_from(Section(t, f"{path} [[fault]] #{i + 1}")) for i, t in enumerate(tables)]
    root.finish()
    rules += [parse_rule(t) for t in extra or []]
    return FaultPlan(tuple(rules), s if seed is None else seed)


def plan_from_options(path: Path | None, inline: list[str] | None, seed: int | None) -> FaultPlan:
    """``--faults FILE`` plus ``--fault SPEC`` options."""
    if path is not None:
        return load_fault_plan(path, inline, seed)
    return FaultPlan(tuple(parse_rule(t) for t in inline or []), seed or 0)


def for_node(plan: FaultPlan, node: str) -> FaultPlan:
    """The rules of ``plan`` that act on ``node``'s send path (``car`` or ``tvc``)."""
    return FaultPlan(tuple(r for r in plan.rules if r.node == node), plan.seed)


@dataclass
class _Held:
    release_s: float
    arbitration_id: int
    data: bytes


@dataclass
class FaultStats:
    """Frames each rule acted on (by rule index) and the frames sent by babbling."""

    hits: dict[int, int] = field(default_factory=dict)
    babbled: int = 0


class FaultyPort(PortWrapper):
    """A :class:`Port` whose sends go through a :class:`FaultPlan` (receives pass unchanged except ``bus_gone``).

    ``clock`` is the node's time (s); ``period_s`` converts ``delay_cycles`` into time.
    """

    def __init__(self, port: PortLike, plan: FaultPlan, codec: Codec, clock: Callable[[], float], period_s: float) -> None:
        super().__init__(port)
        self.plan = plan
        self.codec = codec
        self.clock = clock
        self.period_s = period_s
        for r in plan.rules:
            if r.message is not None:
                codec.frame_id(r.message)  # validates the name
        self._rngs = [random.Random(f"{plan.seed}:{i}") for i in range(len(plan.rules))]
        self._held: list[_Held] = []
        self._reorder: dict[int, bytes] = {}
        self._frozen: dict[int, bytes] = {}
        self.stats = FaultStats()

    # the Port interface (counters and close: the wrapped port's) ------------------------------------------
    @property
    def wait_s(self) -> float | None:
        """The wrapped port's time blocked waiting for frames, s (None where it cannot tell)."""
        wait: float | None = getattr(self.port, "wait_s", None)
        return wait

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """Receive (raises BusError while a ``bus_gone`` rule is active)."""
        if self._node_fault(FaultKind.BUS_GONE, count=False, receiving=True):
            self.port.recv(0.0)  # a frame arriving at a downed interface is lost
            raise BusError(f"CAN bus {getattr(self.port, 'description', '')}: interface gone (injected fault)")
        return self.port.recv(timeout_s)

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> None:
        """Send through the plan."""
        t = self.clock()
        if self._node_fault(FaultKind.BUS_GONE):
            raise BusError(f"CAN bus {getattr(self.port, 'description', '')}: interface gone (injected fault)")
        if self._node_fault(FaultKind.SILENT):
            return
        self._release(t)
        babble = self._node_fault(FaultKind.BABBLE)
        if babble:
            rule = next(r for r in self.plan.rules if r.kind is FaultKind.BABBLE)
            rng = self._rngs[self.plan.rules.index(rule)]
            for _ in range(rule.babble_frames):
                self.port.send(0x000, bytes(rng.getrandbits(8) for _ in range(8)))
                self.stats.babbled += 1
        name = self.codec.name_of(arbitration_id)
        out: list[bytes] = [data]
        for i, rule in enumerate(self.plan.rules):
            if rule.kind in NODE_KINDS or rule.message != name:
                continue
            if not rule.active(t):
                if rule.kind in (FaultKind.FREEZE, FaultKind.STALE_COUNTER):
                    self._frozen[arbitration_id] = data  # the payload (and counter) a freeze will repeat
                continue
            if self._rngs[i].random() >= rule.probability:
                continue
            self.stats.hits[i] = self.stats.hits.get(i, 0) + 1
            out = self._apply(rule, i, arbitration_id, out, t)
        for d in out:
            self.port.send(arbitration_id, d)
        if arbitration_id in self._reorder and out:
            self.port.send(arbitration_id, self._reorder.pop(arbitration_id))

    # internals --------------------------------------------------------------------------------------------
    def _node_fault(self, kind: FaultKind, count: bool = True, receiving: bool = False) -> bool:
        t = self.clock()
        for i, r in enumerate(self.plan.rules):
            if r.kind is kind and r.active(t) and (r.receive or not receiving):
                if count:
                    self.stats.hits[i] = self.stats.hits.get(i, 0) + 1
                return True
        return False

    def _release(self, t: float) -> None:
        due = [h for h in self._held if h.release_s <= t + 1e-12]
        self._held = [h for h in self._held if h.release_s > t + 1e-12]
        for h in due:
            self.port.send(h.arbitration_id, h.data)

    def _apply(self, rule: FaultRule, i: int, fid: int, frames: list[bytes], t: float) -> list[bytes]:
        k = rule.kind
        name = rule.message
        assert name is not None
        rng = self._rngs[i]
        if k is FaultKind.DROP:
            return []
        if k is FaultKind.DELAY:
            for d in frames:
                self._held.append(_Held(t + rule.delay_cycles * self.period_s, fid, d))
            return []
        if k is FaultKind.DUPLICATE:
            return frames + frames
        if k is FaultKind.REORDER:  # swap pairs: hold this frame, send it after the next one
            if fid in self._reorder or not frames:
                return frames
            self._reorder[fid] = frames[0]
            return frames[1:]
        out: list[bytes] = []
        for d in frames:
            if k is FaultKind.CORRUPT:
                buf = bytearray(d)
                for b in rng.sample(range(8 * len(buf)), min(rule.bits, 8 * len(buf))):
                    buf[b // 8] ^= 1 << (b % 8)
                out.append(bytes(buf))
            elif k is FaultKind.FREEZE:
                out.append(self._frozen.get(fid, d))
            elif k is FaultKind.STALE_COUNTER:  # the counter sticks at its value before the window
                before = self._frozen.get(fid)
                out.append(self.codec.reprotect(name, d, None if before is None else before[1] & 0x0F))
            elif k is FaultKind.WRONG_LENGTH:
                out.append(d[:-1])
            elif k is FaultKind.OUT_OF_RANGE:
                out.append(self.codec.out_of_range_payload(name, d))
            else:
                out.append(d)
        return out
