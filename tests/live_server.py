"""Start a real ``warpgrasp serve`` on 127.0.0.1 for tests, and stop it afterwards."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerURL(str):
    """The server's base URL, with its process (for tests that signal it)."""

    process: subprocess.Popen


@contextmanager
def live_server(env: dict[str, str] | None = None, timeout: float = 60.0) -> Iterator[ServerURL]:
    """Yields the base URL of a server that has answered /readyz; kills it on exit."""
    port = free_port()
    import tempfile

    env = {
        "WARPGRASP_DEMONSTRATIONS_DIR": tempfile.mkdtemp(prefix="warpgrasp-demos-"),
        **(env or {}),
    }
    exe = Path(sys.executable).with_name("warpgrasp")
    proc = subprocess.Popen(
        [str(exe), "serve", "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    key = (env or {}).get("WARPGRASP_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise RuntimeError(
                    f"server exited with {proc.returncode}:\n{proc.stdout.read() if proc.stdout else ''}"
                )
            try:
                if httpx.get(f"{url}/readyz", headers=headers, timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("server did not become ready in time")
            time.sleep(0.2)
        served = ServerURL(url)
        served.process = proc
        yield served
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
