"""A minimal headless-Chromium driver over the DevTools protocol, for the browser tests.

:class:`Browser` starts Debian's ``chromium`` headless on one page (fresh profile, no
network: every host name is unresolvable), connects to its DevTools websocket and
evaluates JavaScript in the page (:meth:`Browser.js`) or takes screenshots
(:meth:`Browser.screenshot`). Only ``Runtime.evaluate``, ``Emulation`` and
``Page.captureScreenshot`` are used.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")

FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # WebGL on the CPU (SwiftShader): newer Chromium wants this opt-in without a GPU
    "--enable-unsafe-swiftshader",
    # offline: no host name resolves (but loopback, for the live viewer), so any outside fetch fails and is logged
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--no-proxy-server",
    "--enable-logging=stderr", "--v=0",
]


class Browser:
    """Headless Chromium showing ``url`` in a ``width`` x ``height`` window (CSS px).

    Use as a context manager; the process is killed on exit. ``log`` collects Chromium's
    stderr (console lines included)."""

    def __init__(self, profile: Path, url: str, width: int = 1400, height: int = 1000) -> None:
        profile.mkdir(parents=True, exist_ok=True)
        (profile / "DevToolsActivePort").unlink(missing_ok=True)
        self.log_path = profile / "chromium.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [str(CHROMIUM), *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
             f"--window-size={width},{height}", url],
            stdout=subprocess.DEVNULL, stderr=self._log, start_new_session=True)
        self.loop = asyncio.new_event_loop()
        self._id = 0
        try:
            port = self._port(profile)
            targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10).read())
            ws = next(t["webSocketDebuggerUrl"] for t in targets if t.get("type") == "page")
            from tornado.websocket import websocket_connect

            async def connect():
                return await websocket_connect(ws, max_message_size=1 << 28)

            self.conn = self.loop.run_until_complete(connect())
            self.call("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        except BaseException:
            self.close()
            raise

    def _port(self, profile: Path, timeout: float = 30.0) -> int:
        f = profile / "DevToolsActivePort"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if f.exists() and f.read_text().strip():
                return int(f.read_text().splitlines()[0])
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited ({self.proc.returncode}): {self.log()[-2000:]}")
            time.sleep(0.05)
        raise RuntimeError("chromium did not open its DevTools port")

    def call(self, method: str, params: dict | None = None, timeout: float = 60.0) -> dict:
        """One DevTools command; its ``result``."""
        self._id += 1
        mid = self._id

        async def go():
            await self.conn.write_message(json.dumps({"id": mid, "method": method, "params": params or {}}))
            while True:
                msg = await asyncio.wait_for(self.conn.read_message(), timeout)
                if msg is None:
                    raise RuntimeError("DevTools connection closed")
                data = json.loads(msg)
                if data.get("id") == mid:
                    if "error" in data:
                        raise RuntimeError(f"{method}: {data['error']}")
                    return data["result"]

        return self.loop.run_until_complete(go())

    def js(self, expression: str):
        """Evaluate ``expression`` in the page and return its value (JSON); a thrown
        exception is raised here."""
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression[:80]}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0):
        """Poll ``expression`` until it is truthy (a throw counts as not yet); return it."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                v = self.js(expression)
            except RuntimeError:  # the page is not there yet
                v = None
            if v:
                return v
            time.sleep(0.05)
        raise TimeoutError(expression)

    def screenshot(self, path: Path) -> Path:
        """A PNG of the viewport."""
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self) -> None:
        try:  # chromium and its helpers, the process group this driver started
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)
        self._log.close()
        self.loop.close()

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
