"""A picture of a Rerun recording for the docs: Rerun's web viewer in headless Chromium.

    .venv/bin/python scripts/view_screenshot.py REC.rrd PICTURE.png [--wait 25] [--size 1600x1000]

Starts ``rerun --web-viewer`` on 127.0.0.1 (with Rerun's analytics off: ``CI`` set for it, and the
viewer page opened with ``analytics=off``), opens the page in Debian's ``chromium`` (headless,
software WebGL, no background networking, a throw-away profile), waits for the recording to load,
and saves what the page shows through the DevTools protocol (tornado's websocket client, which the
``test`` and ``dask`` extras install). Both process groups are stopped at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from tornado.websocket import websocket_connect

from gtrefine.io.recording import viewer_env

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for(url: str, seconds: float) -> str:
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                return response.read().decode()
        except OSError:
            if time.monotonic() > deadline:
                raise SystemExit(f"{url}: no answer after {seconds:.0f} s")
            time.sleep(0.5)


async def capture(devtools: int, page: str, wait: float, size: tuple[int, int]) -> bytes:
    targets = json.loads(wait_for(f"http://127.0.0.1:{devtools}/json/list", 30))
    socket_url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
    connection = await websocket_connect(socket_url, max_message_size=1 << 28)
    counter = 0

    async def call(method: str, **params) -> dict:
        nonlocal counter
        counter += 1
        await connection.write_message(
            json.dumps({"id": counter, "method": method, "params": params})
        )
        while True:
            message = json.loads(await connection.read_message())
            if message.get("id") == counter:
                return message.get("result", {})

    await call(
        "Emulation.setDeviceMetricsOverride",
        width=size[0],
        height=size[1],
        deviceScaleFactor=1,
        mobile=False,
    )
    await call("Page.navigate", url=page)
    await asyncio.sleep(wait)
    shot = await call("Page.captureScreenshot", format="png")
    connection.close()
    return base64.b64decode(shot["data"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("picture", type=Path)
    parser.add_argument(
        "--wait", type=float, default=25.0, help="Seconds for the viewer to load (default 25)."
    )
    parser.add_argument(
        "--size", default="1600x1000", help="Page size WIDTHxHEIGHT (default 1600x1000)."
    )
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    web, grpc, devtools = free_port(), free_port(), free_port()
    viewer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rerun",
            "--web-viewer",
            "--bind",
            "127.0.0.1",
            "--web-viewer-port",
            str(web),
            "--port",
            str(grpc),
            "--renderer",
            "webgl",
            str(args.recording),
        ],
        env=viewer_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    with tempfile.TemporaryDirectory() as profile:
        browser = subprocess.Popen(
            [
                "chromium",
                *CHROMIUM_FLAGS,
                f"--user-data-dir={profile}",
                f"--remote-debugging-port={devtools}",
                f"--window-size={size[0]},{size[1]}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            wait_for(f"http://127.0.0.1:{web}/", 60)
            source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc}/proxy", safe="")
            page = f"http://127.0.0.1:{web}/?url={source}&renderer=webgl&analytics=off"
            png = asyncio.run(capture(devtools, page, args.wait, size))
        finally:
            for process in (
                browser,
                viewer,
            ):  # each in its own group: the viewer binary under python -m rerun too
                os.killpg(process.pid, signal.SIGTERM)
                process.wait(timeout=20)
    args.picture.write_bytes(png)
    print(f"wrote {args.picture} ({len(png):,} bytes) from {args.recording}")


if __name__ == "__main__":
    main()
