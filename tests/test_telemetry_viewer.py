"""The recording in the real Rerun viewer: open a saved .rrd with the default blueprint and take a screenshot
(``rerun FILE.rrd --screenshot-to shot.png --window-size 1600x900`` under Xvfb with Mesa's software renderer)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tvhil.cli import main
from tvhil.telemetry.viewer import screenshot


def _display_reason() -> str | None:
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    if shutil.which("xvfb-run") is None:
        return "no X server: neither DISPLAY nor xvfb-run (apt-get install xvfb mesa-vulkan-drivers libgl1-mesa-dri)"
    return None


def test_viewer_screenshot_of_a_demo_recording(tmp_path: Path) -> None:
    why = _display_reason()
    if why:
        pytest.skip(why)
    rrd = tmp_path / "demo.rrd"
    assert main(["demo", "double-lane-change", "--duration", "3", "--rerun", f"save={rrd}"]) == 0
    png = tmp_path / "shot.png"
    try:
        screenshot(rrd, png, window_size="1600x900", timeout_s=240.0)
    except Exception as exc:  # noqa: BLE001 - an X server that cannot run the viewer (no GL/Vulkan at all)
        if "xvfb" in str(exc).lower() or "display" in str(exc).lower() or "adapter" in str(exc).lower():
            pytest.skip(f"the viewer cannot run here: {exc}")
        raise
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    h, w = img.shape[:2]
    assert w >= 1600 and h >= 900 and abs(w / h - 16 / 9) < 0.02
    # not a blank window: plots draw lines in many colours over the dark background
    rgb = np.asarray(img[..., :3], dtype=np.float64)
    assert rgb.std() > 0.03
    colours = np.unique((rgb[::4, ::4] * 15).round().reshape(-1, 3), axis=0)
    assert len(colours) > 50
