"""The port on python-can's real ``udp_multicast`` sockets, inside a private loopback-only network namespace: the
kernel keeps a port's own multicast loopback copies from it, every other receiver still gets its frames (a plain
python-can bus included), and where the filter is unavailable the port drops the copies itself."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from tests.netns import require_netns, run_in_netns

_SCRIPT = r"""
import json, sys
import can
from tvhil.can import transport
from tvhil.can.transport import BusConfig, open_bus

if sys.argv[1] == "no-filter":
    transport._own_frames_filtered = lambda sock: None
ch = "239.74.0.7"
a = open_bus(BusConfig("udp_multicast", ch))
b = open_bus(BusConfig("udp_multicast", ch))
plain = can.Bus(interface="udp_multicast", channel=ch)   # python-can's own bus, as can.logger would open it
for k in range(3):
    a.send(0x150, bytes([k, 0xAB]))
got_b = [b.recv(1.0) for _ in range(3)]
got_plain = [plain.recv(1.0) for _ in range(3)]
own = a.recv(0.2)          # nothing: its own copies were filtered or dropped
b.send(0x0A0, b"\x01\x02\x03")
answer = a.recv(1.0)
print(json.dumps({
    "kernel": a._fast is not None and a._fast.kernel_drops_own,
    "b": [[f.arbitration_id, f.data.hex()] for f in got_b if f is not None],
    "plain": [[m.arbitration_id, bytes(m.data).hex()] for m in got_plain if m is not None],
    "own": None if own is None else own.arbitration_id,
    "answer": None if answer is None else [answer.arbitration_id, answer.data.hex()],
    "a_echoes_dropped": a.echoes_dropped, "b_echoes_dropped": b.echoes_dropped,
}))
a.close(); b.close(); plain.shutdown()
"""


@pytest.mark.netns
@pytest.mark.parametrize("mode", ["kernel-filter", "no-filter"])
def test_a_port_never_receives_its_own_frames_and_others_get_them(mode: str, tmp_path: Path) -> None:
    require_netns()
    script = tmp_path / "udp_echo.py"
    script.write_text(_SCRIPT)
    proc = run_in_netns([sys.executable, str(script), mode], timeout_s=60)
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    sent = [[0x150, f"{k:02x}ab"] for k in range(3)]
    assert r["b"] == sent and r["plain"] == sent        # the same datagrams for every receiver
    assert r["own"] is None and r["answer"] == [0x0A0, "010203"]
    if mode == "kernel-filter":
        assert r["kernel"] is True and r["a_echoes_dropped"] == 0   # the copies never reached the port
    else:
        assert r["kernel"] is False and r["a_echoes_dropped"] == 3  # received, recognised, dropped


def test_the_filter_program_drops_exactly_one_source_port() -> None:
    """The BPF program as the kernel reads it: load the half-word at 0 (UDP source port), compare, drop or keep."""
    from tvhil.can.transport import _BPF_INSN, _drop_source_port_filter

    prog = [_BPF_INSN.unpack_from(_drop_source_port_filter(43706), i * _BPF_INSN.size) for i in range(4)]
    assert prog == [(0x28, 0, 0, 0), (0x15, 0, 1, 43706), (0x06, 0, 0, 0), (0x06, 0, 0, 0xFFFFFFFF)]
