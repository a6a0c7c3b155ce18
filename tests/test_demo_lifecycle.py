"""The two-process ``tvhil demo`` as a process (issue 19): a signal to it stops both children and flushes every
output; no temporary folder is left; its CAN log holds every frame, in time order; it starts from any folder; a
child's error is reported once, with its exit status. The runs over udp_multicast happen inside a private network
namespace (skipped where unavailable)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from tests.netns import REPO_ROOT, require_netns, run_in_netns
from tvhil.cli import main
from tvhil.can.codec import load_database
from tvhil.telemetry.trace import Trace
from tvhil.can.transport import Frame, read_log

#: the controller's messages (what the car's log receives from the other process)
TVC_MESSAGES = ("TVC_TORQUE_CMD", "TVC_STATUS")


def _controller_frames_in(frames: list[Frame]) -> dict[str, int]:
    db = load_database()
    names = {db.get_message_by_name(n).frame_id: n for n in TVC_MESSAGES}
    return dict(Counter(names[f.arbitration_id] for f in frames if f.arbitration_id in names))


def _assert_log_complete_and_ordered(log: Path, controller: dict[str, object]) -> None:
    frames = list(read_log(log))
    sent = controller["frames_sent"]
    assert isinstance(sent, dict)
    assert _controller_frames_in(frames) == {n: sent[n] for n in TVC_MESSAGES}, \
        "the car's log must hold every frame the controller sent, its last ones included"
    stamps = [f.timestamp_s for f in frames]
    back = max((a - b for a, b in zip(stamps, stamps[1:])), default=0.0)
    assert back <= 0.0, f"log time stamps go backwards by up to {back * 1e3:.3f} ms"


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_to_the_demo_stops_both_children_and_flushes_everything(tmp_path: Path, sig: str) -> None:
    require_netns()
    proc = run_in_netns([sys.executable, str(REPO_ROOT / "tests" / "scripts" / "demo_signal.py"), str(tmp_path), sig])
    assert proc.returncode == 0, proc.stderr
    res = json.loads((tmp_path / "result.json").read_text())
    err = (tmp_path / "demo.err").read_text()
    assert res["running_when_signalled"] and len(res["children"]) == 2, (res, err)
    assert res["rc"] == 128 + getattr(signal, sig), (res, err)
    assert res["alive"] == [], "a child outlived the demo"
    assert res["left_in_tmpdir"] == []
    assert "Traceback" not in err and err.count("tvhil:") == 1, err
    assert f"stopped by {sig}" in err
    tr = Trace.read_csv(tmp_path / "car.csv")
    assert 0 < tr["t_s"][-1] < 120.0  # written, and cut short
    s = json.loads((tmp_path / "demo.json").read_text())
    assert s["stopped_by"] == sig and s["kpis"] is None  # a cut-short maneuver has no KPIs
    assert s["vehicle"]["cycles"] > 0 and s["controller"]["cycles"] > 0
    assert "cut short by " + sig in (tmp_path / "demo.out").read_text()
    _assert_log_complete_and_ordered(tmp_path / "demo.log", s["controller"])


def test_children_of_a_killed_demo_stop_on_their_own(tmp_path: Path) -> None:
    """SIGKILL cannot be handled, but it closes the children's stdin: both stop, and the car still writes its trace.
    (The demo's temporary folder is left then: nothing of the demo runs to remove it.)"""
    require_netns()
    proc = run_in_netns([sys.executable, str(REPO_ROOT / "tests" / "scripts" / "demo_signal.py"), str(tmp_path),
                         "SIGKILL"])
    assert proc.returncode == 0, proc.stderr
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["running_when_signalled"] and len(res["children"]) == 2 and res["rc"] == -signal.SIGKILL, res
    assert res["alive"] == [], "a child outlived the killed demo"
    assert 0 < Trace.read_csv(tmp_path / "car.csv")["t_s"][-1] < 120.0


def test_demo_from_another_folder_logs_every_frame_in_order_and_leaves_no_temp_folder(tmp_path: Path) -> None:
    """Started from a folder holding another ``tvhil`` package (the folder above a clone, an old checkout), the
    children still run this tvhil; the car's log holds the controller's last frames; nothing is left in TMPDIR."""
    require_netns()
    here = tmp_path / "elsewhere"
    (here / "tvhil").mkdir(parents=True)
    (here / "tvhil" / "__init__.py").write_text("raise ImportError('the tvhil folder in the current folder was imported')\n")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    log, summary = tmp_path / "demo.asc", tmp_path / "demo.json"
    proc = run_in_netns([
        "env", "-C", str(here), f"TMPDIR={tmp}", sys.executable, "-P", "-m", "tvhil.cli",
        "demo", "step-steer", "--duration", "2", "--interface", "udp_multicast", "--channel", "239.74.0.12",
        "--log", str(log), "--summary-json", str(summary),
    ])
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp.iterdir()) == []
    s = json.loads(summary.read_text())
    assert s["vehicle"]["cycles"] == 200 and s["stopped_by"] is None and s["kpis"] is not None
    _assert_log_complete_and_ordered(log, s["controller"])


def test_demo_child_failure_one_error_line_its_status_and_no_temp_folder(tmp_path: Path) -> None:
    """Both children fail to open a SocketCAN interface that does not exist (no kernel CAN here, or no such
    device): one error line with one prefix, the children's exit status 3, the temporary folder removed."""
    import os

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.run([sys.executable, "-m", "tvhil.cli", "demo", "--interface", "socketcan", "--channel",
                           "tvhilnone0", "--duration", "1"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "TMPDIR": str(tmp)})
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].count("tvhil: error:") == 1, proc.stderr
    assert "failed: cannot open CAN bus (interface 'socketcan', channel 'tvhilnone0')" in lines[0]
    assert list(tmp.iterdir()) == []


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def test_socketcan_without_kernel_can_points_to_the_vm_script(capsys: pytest.CaptureFixture[str]) -> None:
    if _kernel_has_can():
        pytest.skip("this kernel has SocketCAN")
    assert main(["sim", "--interface", "socketcan", "--channel", "vcan0"]) == 3
    err = capsys.readouterr().err
    assert "no SocketCAN" in err and "tests/vcan/run-in-vm.sh" in err and err.count("\n") == 1


def test_vcan_up_without_the_module_points_to_the_vm_script() -> None:
    import argparse

    from tvhil.commands import vcan
    from tvhil.errors import BusError

    def runner(cmd: object) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess([], 1, "", "modprobe: FATAL: Module vcan not found in directory /lib/x\n")

    with pytest.raises(BusError) as info:
        vcan.run(argparse.Namespace(action="up", channel="vcan0", run=True), runner)
    text = str(info.value)
    assert "Module vcan not found" in text and "tests/vcan/run-in-vm.sh" in text and "\n" not in text


@pytest.mark.parametrize("command", ["demo", "sim", "run"])
def test_unknown_interface_is_a_usage_error(capsys: pytest.CaptureFixture[str], command: str) -> None:
    assert main([command, "--interface", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown CAN interface 'nosuch'" in err and "udp_multicast" in err, err


def test_udp_multicast_channel_must_be_a_multicast_address(tmp_path: Path) -> None:
    """The error says what is wrong with the channel (and nothing else), for the demo and for each node."""
    require_netns()  # the old code tried to open the bus: only ever inside the namespace
    for command in ("demo", "sim", "run"):
        for channel in ("notanip", "10.0.0.1"):
            proc = run_in_netns([sys.executable, "-m", "tvhil.cli", command, "--interface", "udp_multicast",
                                 "--channel", channel, "--duration", "1"], timeout_s=120)
            assert proc.returncode == 2, (command, channel, proc.stderr)
            assert proc.stderr == f"tvhil: error: udp_multicast channel {channel!r} is not an IP multicast group " \
                                  "(IPv4 224.0.0.0/4, e.g. 239.74.0.1, or IPv6 ff00::/8)\n", proc.stderr
