"""Screenshot a page (the Rerun web viewer) in headless Chromium: ``python -m shipsync.viewer.snapshot URL OUT.png``.

Drives Chromium over the DevTools protocol on a pipe (``--remote-debugging-pipe``: NUL-terminated JSON
on file descriptors 3 and 4), so no websocket client is needed. Waits until the page has drawn
something other than its background, keeps the console messages, and always kills the browser it
started. Chromium runs with a fresh profile, no GPU, no sandbox and no background networking.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--no-default-browser-check",
    "--remote-debugging-pipe",
)


class SnapshotError(RuntimeError):
    """The browser could not be started, or the page did not render in time."""


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass
class Snapshot:
    png: bytes
    console: list[str] = field(default_factory=list)
    exceptions: list[str] = field(default_factory=list)
    title: str = ""
    seconds: float = 0.0
    state: bytes | None = None  # the web viewer's encoded viewer state (see :func:`viewer_state`)


# the Rerun web viewer's page keeps its handle as ``window._handle``; ``viewer_state()`` is the encoded
# state answer of its viewer-control API (recordings, their timelines' ranges, the time cursor)
_STATE_JS = """(() => { const h = window._handle; if (!h || !h.viewer_state) return null;
  const b = h.viewer_state(); let s = ''; for (let i = 0; i < b.length; i += 0x8000)
  s += String.fromCharCode.apply(null, b.subarray(i, i + 0x8000)); return btoa(s); })()"""


class _Pipe:
    def __init__(self, proc: subprocess.Popen[bytes], to_chrome: int, from_chrome: int) -> None:
        self.proc, self.w, self.r = proc, to_chrome, from_chrome
        self.buf = b""
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def _read_one(self, deadline: float) -> dict[str, Any]:
        import select

        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SnapshotError("timed out waiting for the browser")
            ready, _, _ = select.select([self.r], [], [], min(left, 0.5))
            if ready:
                chunk = os.read(self.r, 1 << 20)
                if not chunk:
                    raise SnapshotError(f"browser exited (code {self.proc.poll()})")
                self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict[str, Any] | None = None, *, session: str | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        self.next_id += 1
        msg: dict[str, Any] = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            try:
                reply = self._read_one(deadline)
            except SnapshotError as exc:
                raise SnapshotError(f"{method}: {exc}") from None
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise SnapshotError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def drain(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        try:
            while True:
                self.events.append(self._read_one(deadline))
        except SnapshotError as exc:
            if "timed out" not in str(exc):
                raise


def _drawn(png: bytes) -> float:
    """Fraction of pixels that differ from the most common colour (the page background)."""
    import io

    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB").resize((160, 100))
    colors = img.getcolors(160 * 100) or []
    top = max(c for c, _ in colors) if colors else 160 * 100
    return 1.0 - top / (160 * 100)


def snapshot(url: str, *, width: int = 1600, height: int = 1000, timeout: float = 60.0, settle: float = 3.0,
             min_drawn: float = 0.02, until: Callable[[bytes], bool] | None = None,
             until_state: Callable[[ViewerState], bool] | None = None, stable_s: float = 0.0,
             chromium: str | None = None) -> Snapshot:
    """Load ``url``, wait until it has drawn at least ``min_drawn`` of its pixels (and, with ``until``,
    until ``until(png)`` holds; with ``until_state``, until the Rerun viewer's own state satisfies it),
    then ``settle`` s more; with ``stable_s``, then until two screenshots ``stable_s`` apart are the same
    (a recording still streaming in changes the page even with the cursor at its end: a server replays
    its buffer newest first). The viewer's state at the end is in ``Snapshot.state``."""
    exe = chromium or find_chromium()
    if exe is None:
        raise SnapshotError("no chromium on PATH (Debian: apt-get install chromium)")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="shipsync-chromium-", ignore_cleanup_errors=True) as profile:
        r_chrome, w_parent = os.pipe()   # parent → chrome (chrome reads fd 3)
        r_parent, w_chrome = os.pipe()   # chrome → parent (chrome writes fd 4)

        def child_fds() -> None:
            import fcntl

            # via fds ≥ 10 first, so that neither pipe end is clobbered when it already sits on 3 or 4
            hi_r, hi_w = fcntl.fcntl(r_chrome, fcntl.F_DUPFD, 10), fcntl.fcntl(w_chrome, fcntl.F_DUPFD, 10)
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            pass_fds=(3, 4, r_chrome, w_chrome), preexec_fn=child_fds,
        )
        os.close(r_chrome)
        os.close(w_chrome)
        try:
            pipe = _Pipe(proc, w_parent, r_parent)
            deadline = t0 + timeout
            targets = pipe.call("Target.getTargets")["targetInfos"]
            page = next(t["targetId"] for t in targets if t["type"] == "page")
            sid = pipe.call("Target.attachToTarget", {"targetId": page, "flatten": True})["sessionId"]
            for domain in ("Page", "Runtime"):
                pipe.call(f"{domain}.enable", session=sid)
            pipe.call("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=sid)
            pipe.call("Page.navigate", {"url": url}, session=sid)
            png = b""

            def state() -> bytes | None:
                reply = pipe.call("Runtime.evaluate", {"expression": _STATE_JS, "returnByValue": True},
                                  session=sid, timeout=max(10.0, deadline - time.monotonic()))
                value = reply.get("result", {}).get("value")
                return base64.b64decode(value) if isinstance(value, str) else None

            def ready(png: bytes) -> bool:
                if _drawn(png) < min_drawn or (until is not None and not until(png)):
                    return False
                if until_state is None:
                    return True
                raw = state()
                return raw is not None and until_state(ViewerState.parse(raw))

            def shot() -> bytes:
                # a software-rendered frame of a big recording can take long on a loaded machine
                left = max(10.0, deadline - time.monotonic())
                reply = pipe.call("Page.captureScreenshot", {"format": "png"}, session=sid, timeout=left)
                return base64.b64decode(reply["data"])

            while time.monotonic() < deadline:
                pipe.drain(1.0)
                png = shot()
                if ready(png):
                    pipe.drain(settle)
                    png = shot()
                    while stable_s > 0 and time.monotonic() < deadline:
                        pipe.drain(stable_s)
                        again = shot()
                        if again == png:
                            break
                        png = again
                    else:
                        if stable_s > 0:
                            raise SnapshotError(f"page kept changing for {timeout:.0f} s: {url}")
                    break
            else:
                what = f"less than {min_drawn:.0%} of its pixels" if _drawn(png) < min_drawn else "what was asked"
                raise SnapshotError(f"page drew {what} in {timeout:.0f} s: {url}")
            # from the browser, not the page: a busy render loop must not block reading the title
            title = pipe.call("Target.getTargetInfo", {"targetId": page})["targetInfo"].get("title", "")
            snap = Snapshot(png=png, title=title, seconds=time.monotonic() - t0, state=state())
            for ev in pipe.events:
                if ev.get("method") == "Runtime.consoleAPICalled":
                    args = ev["params"].get("args", [])
                    snap.console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in args))
                elif ev.get("method") == "Runtime.exceptionThrown":
                    snap.exceptions.append(ev["params"]["exceptionDetails"].get("text", ""))
            return snap
        finally:
            os.close(w_parent)
            os.close(r_parent)
            # the browser's helper processes share its new session: end the whole group it leads
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m shipsync.viewer.snapshot", description=__doc__.splitlines()[0])
    p.add_argument("url")
    p.add_argument("out", type=Path)
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--settle", type=float, default=3.0, help="seconds to wait after the first drawing")
    a = p.parse_args(argv)
    try:
        snap = snapshot(a.url, width=a.width, height=a.height, timeout=a.timeout, settle=a.settle)
    except SnapshotError as exc:
        print(f"snapshot: error: {exc}", file=sys.stderr)
        return 1
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_bytes(snap.png)
    print(json.dumps({"out": str(a.out), "seconds": round(snap.seconds, 1), "title": snap.title,
                      "console": snap.console[-10:], "exceptions": snap.exceptions}, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(cli())



def _msg(v: Any) -> dict[int, Any]:
    """A sub-message's fields by number ({} when absent)."""
    from shipsync.viewer.probe import fields

    return dict(fields(v)) if isinstance(v, bytes) else {}


def _int64(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


@dataclass
class ViewerState:
    """What the web viewer says it shows (its viewer-control state answer, read on the wire format):
    the active recording, each timeline's time range and the time cursor, in the timeline's units
    (ns for a duration timeline such as ``sim_time``)."""

    raw: bytes
    active: str = ""
    ranges: dict[str, tuple[int, int]] = field(default_factory=dict)  # of the active recording
    cursor: tuple[str, int] | None = None
    views: list[str] = field(default_factory=list)

    @classmethod
    def parse(cls, raw: bytes) -> ViewerState:
        # GetViewerStateResponse: active_store_id 2, recordings 3 (ViewerRecording: store_id 1,
        # timelines 2 (ViewerTimeline: timeline 1 (name 1), time_range 3 (min 1, max 2)),
        # current_time 3 (TimeCursor: timeline 1 (name 1), time 3 (value 1))), views 5 (name 3)
        from shipsync.viewer.probe import fields

        st = cls(raw)
        recordings = []
        for n, v in fields(raw):
            if n == 2 and isinstance(v, bytes):
                st.active = v.decode()
            elif n == 3 and isinstance(v, bytes):
                recordings.append(v)
            elif n == 5 and isinstance(v, bytes):
                st.views += [x.decode() for m, x in fields(v) if m == 3 and isinstance(x, bytes)]
        for rec in recordings:
            parts = list(fields(rec))
            store = next((x.decode() for m, x in parts if m == 1 and isinstance(x, bytes)), "")
            if st.active and store != st.active:
                continue
            for m, x in parts:
                if m == 2 and isinstance(x, bytes):
                    tl = dict(fields(x))
                    name = _msg(tl.get(1)).get(1)
                    rng = tl.get(3)
                    if isinstance(name, bytes) and isinstance(rng, bytes):
                        r = _msg(rng)
                        st.ranges[name.decode()] = (_int64(int(r.get(1, 0))), _int64(int(r.get(2, 0))))
                elif m == 3 and isinstance(x, bytes):
                    cur = dict(fields(x))
                    name = _msg(cur.get(1)).get(1)
                    t = _msg(cur.get(3)).get(1)
                    if isinstance(name, bytes) and t is not None:
                        st.cursor = (name.decode(), _int64(int(t)))
            break
        return st

    def at_end(self, timeline: str, end_ns: int, tol_ns: int = 0) -> bool:
        """The recording's ``timeline`` reaches ``end_ns`` and the time cursor is at its end."""
        rng = self.ranges.get(timeline)
        return (rng is not None and rng[1] >= end_ns - tol_ns and self.cursor is not None
                and self.cursor[0] == timeline and self.cursor[1] >= rng[1] - tol_ns)
