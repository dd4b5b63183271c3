"""Headless Chromium shows the dashboard's recording in Rerun's web viewer, all on loopback.

Chromium (Debian package; `make sysdeps` installs it) is driven over --remote-debugging-pipe by a
small stdlib CDP client, so no debugging port is opened and nothing is downloaded. Every request
the page makes off loopback goes to a dead proxy (127.0.0.1:9). The test passes when the viewer
has drawn the plotted streams: pixels in the dashboard's own series colours (orange = desired
angle, sky blue = actual angle) that the loading screen does not have. Screenshots are kept in
artifacts/.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dashboards import blueprint as bp
from dashboards import sinks

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "artifacts"
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--proxy-server=http://127.0.0.1:9",
    "--window-size=1280,800",
    "--remote-debugging-pipe",
]
WIDTH, HEIGHT = 1280, 800
MIN_PIXELS = 500  # per series colour; a drawn 2-px line across one plot is about 1000


def find_chromium() -> str:
    for name in ("/usr/bin/chromium", "chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail(
        "Debian chromium is not installed: the browser test cannot run. Run `make sysdeps` "
        "(as root: apt-get install chromium) and re-run the tests.",
        pytrace=False,
    )


def write_rrd(path: str) -> None:
    """Run in a child process: 4 s of 1 kHz telemetry through the real Bridge into an .rrd."""
    import rerun as rr
    from test_dashboard import batches

    from dashboards.bridge import Bridge

    rec = rr.RecordingStream("mrm-hil", recording_id="browser-test")
    rec.set_sinks(rr.FileSink(path))
    bridge = Bridge(rec, urdf_path=REPO / "config/urdf/mrm2.urdf", live=False, clock=lambda: 1.7e9)
    for i, payload in enumerate(batches(0, 4000, size=500)):
        bridge.on_telemetry("mrm/mrm2/telemetry", payload, 1.7e9 + i * 0.5)
        bridge.flush()
    rec.flush()
    rec.disconnect()


class PipeCdp:
    """Chrome DevTools Protocol over the pipe pair Chromium reads on fd 3 and writes on fd 4."""

    def __init__(self, chromium: str, user_data_dir: str) -> None:
        to_r, self._to_w = os.pipe()
        self._from_r, from_w = os.pipe()
        # A tiny trampoline puts our pipe ends on fds 3/4 in the child, then becomes chromium.
        tramp = (
            "import fcntl, os, sys; r, w = (fcntl.fcntl(int(a), fcntl.F_DUPFD, 10) for a in sys.argv[1:3]); "
            "os.dup2(r, 3); os.dup2(w, 4); "
            "os.execv(sys.argv[3], sys.argv[3:])"
        )
        self.proc = subprocess.Popen(
            [sys.executable, "-c", tramp, str(to_r), str(from_w), chromium, *CHROMIUM_FLAGS,
             f"--user-data-dir={user_data_dir}", "about:blank"],
            pass_fds=(to_r, from_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        os.close(to_r)
        os.close(from_w)
        self._buf = b""
        self._next = 0

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout_s: float = 60.0) -> dict[str, Any]:  # fmt: skip
        self._next += 1
        msg: dict[str, Any] = {"id": self._next, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._to_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" not in self._buf:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise AssertionError(f"chromium gave no reply to {method}")
                chunk = os.read(self._from_r, 1 << 20)
                if not chunk:
                    raise AssertionError(f"chromium closed the pipe during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._next:
                if "error" in reply:
                    raise AssertionError(f"{method}: {reply['error']}")
                return dict(reply.get("result", {}))

    def close(self) -> None:
        with contextlib.suppress(AssertionError, OSError):
            self.call("Browser.close", timeout_s=5)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_w)
        os.close(self._from_r)


def colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return int((np.abs(img - np.array(rgb, dtype=np.int16)).max(axis=-1) <= tol).sum())


def test_web_viewer_renders_the_recording_in_headless_chromium(tmp_path: Path) -> None:
    chromium = find_chromium()
    rrd = tmp_path / "browser.rrd"
    tests_dir = str(REPO / "tests")
    code = (
        f"import sys; sys.path.insert(0, {tests_dir!r}); import test_browser as t; t.write_rrd(sys.argv[1])"
    )
    subprocess.run([sys.executable, "-c", code, str(rrd)], cwd=REPO, env=ENV, check=True, timeout=120)
    grpc, web = sinks.free_port(), sinks.free_port()
    server = subprocess.Popen(
        [sinks.rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc),
         "--web-viewer-port", str(web), str(rrd)],
        env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    ARTIFACTS.mkdir(exist_ok=True)
    cdp: PipeCdp | None = None
    try:
        sinks.wait_port(web, 30.0, server)
        sinks.wait_port(grpc, 30.0, server)
        cdp = PipeCdp(chromium, tempfile.mkdtemp(dir=tmp_path))
        # A fresh target opened on the viewer URL (navigating about:blank swaps renderer processes).
        target = cdp.call("Target.createTarget", {"url": sinks.web_url(web, grpc)})
        sid = cdp.call("Target.attachToTarget", {"targetId": target["targetId"], "flatten": True})[
            "sessionId"
        ]
        metrics = {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False}
        cdp.call("Emulation.setDeviceMetricsOverride", metrics, sid)

        def shot() -> bytes:
            return base64.b64decode(cdp.call("Page.captureScreenshot", {"format": "png"}, sid)["data"])

        t_start = time.monotonic()
        loading = shot()
        (ARTIFACTS / "browser_loading.png").write_bytes(loading)
        base_orange, base_blue = colour_pixels(loading, bp.DESIRED), colour_pixels(loading, bp.ACTUAL)
        deadline = time.monotonic() + 120.0
        best = (0, 0)
        final = loading
        while time.monotonic() < deadline:
            final = shot()
            best = (colour_pixels(final, bp.DESIRED), colour_pixels(final, bp.ACTUAL))
            print(f"t={time.monotonic() - t_start:.1f}s colour pixels {best}")
            if min(best) > MIN_PIXELS:
                break
            time.sleep(1.0)  # polling a renderer we cannot get an event from
        (ARTIFACTS / "browser_dashboard.png").write_bytes(final)
        assert min(best) > MIN_PIXELS, (
            f"viewer did not draw the streams: {best} desired/actual-coloured pixels "
            f"(loading screen had {base_orange}/{base_blue}); see artifacts/browser_dashboard.png"
        )
        assert best[0] > 10 * (base_orange + 10) and best[1] > 10 * (base_blue + 10)
    finally:
        if cdp is not None:
            cdp.close()
        server.terminate()
        server.wait(timeout=10)
