"""A real ComfyUI for the integration tests: set-up, a server process, and an API client.

`../shared/comfyui/setup.sh DEST PACK` builds ComfyUI 0.3.64 and its own venv (CPU torch); the pack
is linked into its custom_nodes/ under the name `comfyui-anymole` and pip-installed (editable) there.
The server runs on 127.0.0.1 with --cpu and its own output/temp/input/user folders, and is stopped by
its pid. The client speaks ComfyUI's HTTP API (POST /prompt, GET /history, /object_info, ...) and
follows one prompt over the websocket until it succeeds, fails or is interrupted.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import websocket

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared"))
SETUP = SHARED / "comfyui" / "setup.sh"
PACK_NAME = "comfyui-anymole"  # the folder name under custom_nodes/ (also the web extension's URL)
DEFAULT_HOME = ROOT / ".cache" / "comfyui"


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def skip_or_fail(reason: str) -> None:
    """Skip a test whose tool is missing; in CI (CI=true) fail instead, so a green CI means it ran."""
    import pytest

    if in_ci():
        pytest.fail(f"{reason} (CI=true: these tests must run in CI)")
    pytest.skip(reason)


def api_prompt(workflow: Path, registry, overrides=None) -> dict:
    """A shipped UI workflow as an API prompt, by the pack's own converter, with widget overrides."""
    from anymole_core.graph.execute import apply_overrides
    from anymole_core.graph.workflow import load_workflow

    graph = load_workflow(json.loads(Path(workflow).read_text()), registry)
    return apply_overrides(graph, overrides, registry).to_api()


def comfyui_home() -> Path:
    return Path(os.environ.get("ANYMOLE_COMFYUI_DIR", DEFAULT_HOME))


def set_up(home: Path, log: Path, timeout: float = 1800.0) -> Path:
    """Build (or reuse) ComfyUI + its venv in `home` with this pack installed; returns the python."""
    home.mkdir(parents=True, exist_ok=True)
    link = home / PACK_NAME
    if not link.is_symlink() or link.resolve() != ROOT.resolve():
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(ROOT, target_is_directory=True)
    with open(log, "a") as f:
        r = subprocess.run(["bash", str(SETUP), str(home), str(link)], stdout=f, stderr=subprocess.STDOUT,
                           timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"ComfyUI set-up failed (exit {r.returncode}); see {log}")
    return home / "venv" / "bin" / "python"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    """A running ComfyUI: its URL, folders and process."""

    home: Path
    base: Path
    port: int
    proc: subprocess.Popen
    log: Path
    started_s: float = 0.0
    env: dict = field(default_factory=dict)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def output_dir(self) -> Path:
        return self.base / "output"

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


FRONTEND_ENV = "ANYMOLE_FRONTEND_ROOT"  # another frontend's static folder (e.g. a newer comfyui-frontend-package)
PINNED_FRONTEND = "1.27.10"  # what ComfyUI 0.3.64's requirements.txt installs into its venv
# The newest comfyui-frontend-package on the index whose queue and history still use ComfyUI 0.3.64's
# /queue and /history routes: from 1.38.4 on they call /jobs (fetchJobs.ts), which 0.3.64 answers with
# 404, so the queue panel and the history stay empty (README, "Tested with").
NEWER_FRONTEND = "1.38.3"
FRONTENDS = (PINNED_FRONTEND, NEWER_FRONTEND)


def frontend_root(home: Path, version: str, log: Optional[Path] = None) -> Optional[Path]:
    """The static folder of `comfyui-frontend-package==version`, pip-installed from the package index into
    `home/frontends/<version>` on first use (ComfyUI's `--front-end-root` serves it); None for the pinned
    one, which ComfyUI serves from its own venv."""
    if version == PINNED_FRONTEND:
        return None
    target = home / "frontends" / version
    static = target / "comfyui_frontend_package" / "static"
    if not (static / "index.html").is_file():
        with open(log or os.devnull, "a") as f:
            subprocess.run([str(python_of(home)), "-m", "pip", "install", "-q", "--no-deps", "--upgrade",
                            "--target", str(target), f"comfyui-frontend-package=={version}"],
                           stdout=f, stderr=subprocess.STDOUT, check=True, timeout=600)
    return static


def frontend_args(root: Optional[Path] = None) -> list[str]:
    """`--front-end-root DIR` for a frontend build (`root`, or $ANYMOLE_FRONTEND_ROOT); by default ComfyUI
    serves the frontend package it pins (1.27.10)."""
    root = root or os.environ.get(FRONTEND_ENV)
    return ["--front-end-root", str(root)] if root else []


def start(home: Path, base: Path, python: Path, threads: int = 1, timeout: float = 180.0,
          frontend: Optional[Path] = None) -> Server:
    """Start the server with its own folders under `base`; wait until it answers."""
    for sub in ("output", "temp", "input", "user/default", "cache"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    # a returning user: no first-run template dialog over the canvas
    (base / "user" / "default" / "comfy.settings.json").write_text(json.dumps({"Comfy.TutorialCompleted": True}))
    port = free_port()
    env = dict(os.environ)
    env.update(OMP_WAIT_POLICY="PASSIVE", OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
               ANYMOLE_CACHE_DIR=str(base / "cache"), PYTHONUNBUFFERED="1")
    env.pop("ANYMOLE_HEADLESS", None)
    log = base / "server.log"
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [str(python), "main.py", "--cpu", "--listen", "127.0.0.1", "--port", str(port),
         "--output-directory", str(base / "output"), "--temp-directory", str(base / "temp"),
         "--input-directory", str(base / "input"), "--user-directory", str(base / "user"),
         "--database-url", "sqlite:///:memory:", "--disable-auto-launch", *frontend_args(frontend)],
        cwd=home / "ComfyUI", env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    server = Server(home, base, port, proc, log, env=env)
    end = t0 + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"ComfyUI exited with code {proc.returncode}:\n{server.log_tail()}")
        try:
            with urllib.request.urlopen(server.url + "/system_stats", timeout=2) as r:
                if r.status == 200:
                    server.started_s = time.monotonic() - t0
                    return server
        except (urllib.error.URLError, ConnectionError, OSError):
            pass
        time.sleep(0.5)
    server.stop()
    raise TimeoutError(f"ComfyUI did not answer in {timeout:.0f}s:\n{server.log_tail()}")


class PromptRejected(Exception):
    """POST /prompt answered 400: the whole prompt failed validation."""

    def __init__(self, body: dict):
        self.body = body
        super().__init__(json.dumps(body)[:2000])


@dataclass
class Run:
    """What one prompt did, as the websocket told it."""

    prompt_id: str
    status: str                     # "success" | "error" | "interrupted"
    messages: list[dict]
    seconds: float
    response: dict

    def of_type(self, kind: str) -> list[dict]:
        return [m["data"] for m in self.messages if m.get("type") == kind]

    @property
    def executed_nodes(self) -> list[str]:
        return [str(d["node"]) for d in self.of_type("executing") if d.get("node") is not None]

    @property
    def cached_nodes(self) -> list[str]:
        return [str(n) for d in self.of_type("execution_cached") for n in d.get("nodes", [])]

    def ui(self, node_id: str) -> dict:
        out = {}
        for d in self.of_type("executed"):
            if str(d.get("node")) == str(node_id):
                out.update(d.get("output") or {})
        return out

    def progress_nodes(self) -> set[str]:
        return {str(d.get("node")) for d in self.of_type("progress")}

    def error(self) -> dict:
        errs = self.of_type("execution_error")
        return errs[0] if errs else {}


class Client:
    """ComfyUI's HTTP + websocket API."""

    def __init__(self, url: str):
        self.url = url
        self.client_id = uuid.uuid4().hex

    def get(self, path: str) -> Any:
        with urllib.request.urlopen(self.url + path, timeout=60) as r:
            return json.load(r)

    def get_bytes(self, path: str) -> tuple[int, bytes, str]:
        try:
            with urllib.request.urlopen(self.url + path, timeout=60) as r:
                return r.status, r.read(), r.headers.get("Content-Type", "")
        except urllib.error.HTTPError as e:
            return e.code, b"", ""

    def post(self, path: str, body: Optional[dict] = None) -> tuple[int, dict]:
        data = json.dumps(body or {}).encode()
        req = urllib.request.Request(self.url + path, data=data, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                text = r.read().decode() or "{}"
                return r.status, json.loads(text) if text.strip().startswith(("{", "[")) else {}
        except urllib.error.HTTPError as e:
            text = e.read().decode() or "{}"
            return e.code, json.loads(text) if text.strip().startswith("{") else {"error": text}

    def queue(self, prompt: dict) -> dict:
        """POST /prompt; PromptRejected when nothing in it is valid."""
        status, body = self.post("/prompt", {"prompt": prompt, "client_id": self.client_id})
        if status != 200:
            raise PromptRejected(body)
        return body

    def run(self, prompt: dict, timeout: float = 900.0, on_message=None) -> Run:
        """Queue a prompt and follow it over the websocket to its end."""
        ws = websocket.create_connection(f"ws://127.0.0.1:{self.url.rsplit(':', 1)[1]}/ws?clientId={self.client_id}",
                                         timeout=timeout)
        try:
            t0 = time.monotonic()
            response = self.queue(prompt)
            pid = response["prompt_id"]
            messages: list[dict] = []
            end = t0 + timeout
            while True:
                ws.settimeout(max(1.0, end - time.monotonic()))
                raw = ws.recv()
                if isinstance(raw, bytes):  # preview images
                    continue
                msg = json.loads(raw)
                data = msg.get("data") or {}
                if data.get("prompt_id") != pid:  # status, and the state a new socket is sent on connecting
                    continue
                messages.append(msg)
                if on_message is not None:
                    on_message(msg)
                kind = msg.get("type")
                if kind in ("execution_success", "execution_error", "execution_interrupted"):
                    status = {"execution_success": "success", "execution_error": "error"}.get(kind, "interrupted")
                    return Run(pid, status, messages, time.monotonic() - t0, response)
                if time.monotonic() > end:
                    raise TimeoutError(f"prompt {pid} did not finish in {timeout:.0f}s")
        finally:
            ws.close()

    def interrupt(self) -> None:
        self.post("/interrupt")


def python_of(home: Path) -> Path:
    return home / "venv" / "bin" / "python"


if __name__ == "__main__":  # manual use: python -m tests._support.comfy_harness HOME -> set up and print
    h = Path(sys.argv[1]) if len(sys.argv) > 1 else comfyui_home()
    print(set_up(h, h / "setup.log"))
