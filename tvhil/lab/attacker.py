"""A third node on the bus that answers every genuine torque command with a replayed, out-of-range or forged
frame (tests of the inverters' receiver). Design notes: docs/design/lab.md."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum

from tvhil.can.codec import Codec, TorqueCmdFrame
from tvhil.can.e2e import COUNTER_MODULO
from tvhil.can.transport import Frame, PortLike, PortWrapper


class AttackKind(str, Enum):
    """What the attacker sends after each genuine command."""

    REPLAY = "replay"
    OUT_OF_RANGE = "out_of_range"
    FORGE = "forge"


@dataclass(frozen=True)
class Attack:
    """One attack.

    Attributes:
        kind: see :class:`AttackKind`.
        age_cycles: ``replay``: how many commands old the replayed frame is.
        t_rl_nm / t_rr_nm: ``forge``: the wheel torques the forged command demands, N m.
        every: attack after every ``every``-th genuine command only.
    """

    kind: AttackKind
    age_cycles: int = 5
    t_rl_nm: float = 0.0
    t_rr_nm: float = 0.0
    every: int = 1


class BusAttacker:
    """The attacker node: its own ``port`` on the bus, its own codec (the same DBC)."""

    def __init__(self, port: PortLike, attack: Attack, codec: Codec | None = None) -> None:
        self.port = port
        self.attack = attack
        self.codec = codec or Codec()
        self._cmd_id = self.codec.frame_id(TorqueCmdFrame)
        self._seen: deque[bytes] = deque(maxlen=max(1, attack.age_cycles) + 1)
        self.genuine_seen = 0
        self.sent = 0

    def react(self) -> None:
        """Read every frame received so far; after each genuine command seen, send one attack frame."""
        while True:
            frame = self.port.recv(0.0)
            if frame is None:
                return
            if frame.arbitration_id == self._cmd_id:
                self._on_command(frame)

    def _on_command(self, frame: Frame) -> None:
        self.genuine_seen += 1
        data = bytes(frame.data)
        self._seen.append(data)
        if self.genuine_seen % self.attack.every:
            return
        payload = self._payload(data)
        if payload is not None:
            self.port.send(self._cmd_id, payload)
            self.sent += 1

    def _payload(self, genuine: bytes) -> bytes | None:
        a = self.attack
        name = "TVC_TORQUE_CMD"
        nxt = ((genuine[1] & 0x0F) + 1) % COUNTER_MODULO
        if a.kind is AttackKind.REPLAY:
            return self._seen[0] if len(self._seen) > a.age_cycles else None
        if a.kind is AttackKind.OUT_OF_RANGE:
            return self.codec.reprotect(name, self.codec.out_of_range_payload(name, genuine), nxt)
        echo = ((genuine[1] >> 4) + 1) % COUNTER_MODULO  # the VEH_IMU counter of the next cycle
        return self.codec.encode(TorqueCmdFrame(a.t_rl_nm, a.t_rr_nm, echo), nxt)[1]


class AttackedPort(PortWrapper):
    """The controller's port, unchanged, except that the attacker reacts right after each genuine command."""

    def __init__(self, port: PortLike, attacker: BusAttacker) -> None:
        super().__init__(port)
        self.attacker = attacker
        self._cmd_id = attacker.codec.frame_id(TorqueCmdFrame)

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> object:
        """Send; after a torque command, the attacker's turn."""
        out = self.port.send(arbitration_id, data, is_extended_id=is_extended_id)
        if arbitration_id == self._cmd_id and not is_extended_id:
            self.attacker.react()
        return out
