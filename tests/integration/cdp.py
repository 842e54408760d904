"""A small Chrome DevTools Protocol client over `websocket-client`: headless Chromium, one page.

Playwright cannot download its browser here (no internet), so the browser tests drive Debian's
chromium directly: start it with a remote-debugging port, open a page, evaluate JavaScript in it
(`Runtime.evaluate`, awaiting promises, values returned as JSON) and take screenshots.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any, Optional

import websocket

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
# flags: headless as root on a closed network (no sandbox, no background connections, no GPU)
FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio")


class JSError(RuntimeError):
    """A JavaScript exception in the page."""


def find_chromium() -> Optional[str]:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, executable: str, width: int = 1600, height: int = 1000, timeout: float = 60.0):
        self.profile = tempfile.mkdtemp(prefix="anymole-chromium-")
        self.proc = subprocess.Popen(
            [executable, *FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-port=0",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.port = self._wait_port(timeout)
        self.ws = websocket.create_connection(self._page_ws(), timeout=timeout, suppress_origin=True)
        self._id = 0
        self.events: list[dict] = []
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def _wait_port(self, timeout: float) -> int:
        f = Path(self.profile) / "DevToolsActivePort"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self.proc.returncode}")
            if f.is_file():
                first = f.read_text().splitlines()[:1]
                if first and first[0].isdigit():
                    return int(first[0])
            time.sleep(0.1)
        raise TimeoutError("chromium did not open its debugging port")

    def _page_ws(self) -> str:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        return pages[0]["webSocketDebuggerUrl"]

    # -- protocol
    def call(self, method: str, wait_s: float = 120.0, **params: Any) -> dict:
        self._id += 1
        mid = self._id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        end = time.monotonic() + wait_s
        while True:
            self.ws.settimeout(max(0.1, end - time.monotonic()))
            msg = json.loads(self.ws.recv())
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)
            if time.monotonic() > end:
                raise TimeoutError(method)

    def evaluate(self, expression: str, timeout: float = 120.0) -> Any:
        """Evaluate JS (an expression, or an async arrow's body via `(async () => {...})()`)."""
        res = self.call("Runtime.evaluate", wait_s=timeout + 5, expression=expression, awaitPromise=True,
                        returnByValue=True, timeout=int(timeout * 1000))
        if "exceptionDetails" in res:
            d = res["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text")
            raise JSError(text)
        return res.get("result", {}).get("value")

    def goto(self, url: str, timeout: float = 60.0) -> None:
        self.call("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'", timeout)

    def wait_for(self, condition: str, timeout: float = 60.0, interval: float = 0.25) -> Any:
        end = time.monotonic() + timeout
        last = None
        while time.monotonic() < end:
            try:
                last = self.evaluate(f"Boolean({condition})", timeout=30)
            except (JSError, websocket.WebSocketTimeoutException):  # not yet, or a page too busy to answer
                last = None
            except RuntimeError as e:  # the page navigated (a reload) while it was asked: ask the new one
                if "navigated" not in str(e) and "context" not in str(e):
                    raise
                last = None
            if last:
                return last
            time.sleep(interval)
        raise TimeoutError(f"page condition not met in {timeout:.0f}s: {condition}")

    def screenshot(self, path: os.PathLike | str) -> Path:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        p = Path(path)
        p.write_bytes(base64.b64decode(data))
        return p

    def console_errors(self) -> list[str]:
        out = []
        for e in self.events:
            if e.get("method") == "Runtime.exceptionThrown":
                out.append(str(e["params"]["exceptionDetails"].get("exception", {}).get("description")))
            elif e.get("method") == "Runtime.consoleAPICalled" and e["params"].get("type") == "error":
                out.append(" ".join(str(a.get("value", a.get("description", ""))) for a in e["params"]["args"]))
        return out

    def close(self) -> None:
        # Debian's /usr/bin/chromium is a shell script that runs the browser as its child: stop the whole
        # process group it leads (its own session), or the browser outlives the test
        try:
            self.ws.close()
        finally:
            self._signal_group(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self.proc.wait(10)
            time.sleep(0.5)
            self._signal_group(signal.SIGKILL)  # anything of the browser's still there
            shutil.rmtree(self.profile, ignore_errors=True)

    def _signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
