"""Screenshots of a Rerun recording as a person sees it: the .rrd served by Rerun's own web viewer on
127.0.0.1 and captured by Debian's chromium, headless with the software rasterizer.

    python scripts/view_screenshot.py RUN.rrd [RUN2.rrd ...] --out-dir DIR [--size 1600x1000 --size 1920x1080]
    python scripts/view_screenshot.py --profiles step,chirp --out-dir docs/view   # bench run each, then capture

Chromium is driven over its DevTools pipe (``--remote-debugging-pipe``: JSON on file descriptors 3
and 4, no socket, no extra package). The viewer is judged loaded when two screenshots taken a
second apart are identical and differ from the viewer's start page; a capture that never settles
fails after ``--timeout`` seconds. Exit 2 (one line on stderr) when chromium or rerun is missing.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}


class HarnessError(Exception):
    pass


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise HarnessError(f"rerun exited with {proc.returncode} before it served port {port}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise HarnessError(f"rerun did not listen on 127.0.0.1:{port} within {timeout_s:g} s")


@contextmanager
def serve(rrd: Path):
    """``rerun --serve-web`` on the loopback; yields the viewer's URL for this recording."""
    rerun = shutil.which("rerun")
    if rerun is None:
        raise HarnessError("the rerun CLI is not on PATH; install it: pip install rerun-sdk")
    web, grpc = free_port(), free_port()
    # its own process group: the ``rerun`` on PATH is a wrapper that starts the viewer binary as a child
    proc = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web),
                             "--port", str(grpc), str(rrd)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_listening(web, proc, 30.0)
        _wait_listening(grpc, proc, 30.0)
        proxy = f"rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        yield f"http://127.0.0.1:{web}/?url={proxy}"
    finally:
        _end_group(proc)


def _end_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the process's whole group (it leads one), SIGKILL after 10 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(10)
            _reap_group(proc.pid)
            return
        except subprocess.TimeoutExpired:
            continue


def _reap_group(pgid: int) -> None:
    """Wait (up to 10 s) until no process of the group is left: the leader's children outlive it briefly."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


class Browser:
    """Headless chromium over the DevTools pipe: one page, navigate, capture."""

    def __init__(self, chromium: str, width: int, height: int):
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # the child reads commands on fd 3 and writes replies on fd 4
        self.proc = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={self._profile.name}", "--remote-debugging-pipe",
             f"--window-size={width},{height}", "about:blank"],
            pass_fds=(3, 4), preexec_fn=_dup_to(to_child_r, from_child_w), start_new_session=True,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self._buffer = b""
        self._next_id = 0
        targets = self.call("Target.getTargets")["targetInfos"]
        page = next(t["targetId"] for t in targets if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page, flatten=True)["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                  mobile=False, session=True)

    def call(self, method: str, session: bool = False, timeout_s: float = 60.0, **params) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_child, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next_id:
                    if "error" in reply:
                        raise HarnessError(f"chromium: {method}: {reply['error'].get('message')}")
                    return reply.get("result", {})
            if time.monotonic() > deadline:
                raise HarnessError(f"chromium did not answer {method} within {timeout_s:g} s")
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise HarnessError("chromium closed its DevTools pipe")
            self._buffer += chunk

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url, session=True)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png", session=True)["data"])

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=5.0)
        except (HarnessError, OSError):
            pass
        try:
            self.proc.wait(10)
            _reap_group(self.proc.pid)  # chromium's helper processes
        except subprocess.TimeoutExpired:
            _end_group(self.proc)
        for fd in (self._to_child, self._from_child):
            os.close(fd)
        self._profile.cleanup()


def _dup_to(read_fd: int, write_fd: int):
    def child() -> None:
        # above 9 first, so that moving one onto 3 or 4 cannot close the other
        a, b = fcntl.fcntl(read_fd, fcntl.F_DUPFD, 10), fcntl.fcntl(write_fd, fcntl.F_DUPFD, 10)
        os.dup2(a, 3)
        os.dup2(b, 4)
    return child


def capture(rrd: Path, sizes: list[tuple[int, int]], out_stem: Path, chromium: str, timeout_s: float = 120.0,
            settle_s: float = 3.0) -> list[Path]:
    """One PNG per size, ``{out_stem}-{W}x{H}.png``; returns their paths."""
    out = []
    with serve(rrd) as url:
        for width, height in sizes:
            browser = Browser(chromium, width, height)
            try:
                blank = browser.screenshot()
                browser.navigate(url)
                png = _settled(browser, blank, timeout_s, settle_s)
            finally:
                browser.close()
            path = out_stem.with_name(f"{out_stem.name}-{width}x{height}.png")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(png)
            out.append(path)
    return out


def _settled(browser: Browser, blank: bytes, timeout_s: float, settle_s: float) -> bytes:
    """The first screenshot equal to the one a second before it, after the page left its start screen."""
    deadline = time.monotonic() + timeout_s
    time.sleep(settle_s)  # the start page ("Starting viewer…") also holds still: give the wasm time first
    previous = None
    while time.monotonic() < deadline:
        shot = browser.screenshot()
        if shot == previous and shot != blank and len(shot) > 60_000:  # the start page is a ~20 kB PNG
            return shot
        previous = shot
        time.sleep(1.0)
    raise HarnessError(f"the viewer did not settle within {timeout_s:g} s")


def run_profile(profile: str, out_dir: Path, extra: list[str]) -> Path:
    """``bench run PROFILE --rerun save:...`` with this checkout's code; returns the .rrd."""
    rrd = out_dir / f"{profile}{'-' + '-'.join(a.lstrip('-') for a in extra) if extra else ''}.rrd"
    res = subprocess.run([sys.executable, "-m", "bench", "run", profile, *extra, "--rerun", f"save:{rrd}", "--json",
                          "--output-dir", str(out_dir)], env=ENV, capture_output=True, text=True)
    if res.returncode not in (0, 1, 3) or not rrd.is_file():
        raise HarnessError(f"bench run {profile} failed ({res.returncode}): {res.stderr.strip()[-300:]}")
    return rrd


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1600x1000, but got '{text}'") from None
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", nargs="*", type=Path, help="recordings to capture")
    ap.add_argument("--profiles", default="", help="comma-separated built-in profiles to run first (bench run);"
                    " 'step+cnftsmc' runs step with --controller cnftsmc")
    ap.add_argument("--out-dir", type=Path, required=True)
    ap.add_argument("--size", type=parse_size, action="append", help="WIDTHxHEIGHT (repeatable; default 1600x1000)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the viewer to settle")
    args = ap.parse_args(argv)
    chromium = find_chromium()
    try:
        if chromium is None:
            raise HarnessError("chromium is not installed; install it: apt-get install -y chromium")
        if shutil.which("rerun") is None:
            raise HarnessError("the rerun CLI is not on PATH; install it: pip install rerun-sdk")
        rrds = list(args.rrd)
        with tempfile.TemporaryDirectory() as tmp:
            for spec in filter(None, args.profiles.split(",")):
                name, _, controller = spec.partition("+")
                rrds.append(run_profile(name, Path(tmp), ["--controller", controller] if controller else []))
            if not rrds:
                raise HarnessError("nothing to capture: give .rrd files or --profiles")
            for rrd in rrds:
                for path in capture(rrd, args.size or [(1600, 1000)], args.out_dir / rrd.stem, chromium, args.timeout):
                    print(path)
    except HarnessError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
