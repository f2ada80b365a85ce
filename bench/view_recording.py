"""Open a Rerun recording in Rerun's own web viewer in headless Chromium, screenshot it, time the load.

Usage:
    python bench/view_recording.py RECORDING.rrd [--png OUT.png] [--width 1920] [--height 1080]
        [--timeout 240] [--chromium /usr/bin/chromium] [--disable-gpu] [--time S [--timeline NAME]]

What it does, as a new user would: serves the file with the installed Rerun CLI
(`rerun --serve-web RECORDING.rrd --bind 127.0.0.1`), opens the printed web-viewer URL
(`http://127.0.0.1:WEB/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3AGRPC%2Frelay`) in headless Chromium
(driven by Playwright; WebGL2 on SwiftShader, since the machine has no GPU), waits until the
recording is shown in full and writes a screenshot of the whole viewer. With ``--time S`` the
time cursor is set to S seconds on the ``sim_time`` timeline (``--timeline`` for another one) and
paused there before the screenshot, through the viewer's own control API
(``WebHandle.viewer_control``, the request ``rerun.Viewer.set_time`` sends); without it the
cursor stays where the viewer puts it (the end of the data).

What it measures, in seconds from the moment the page is opened:
  * app started: the viewer's Wasm is running (``window._handle`` exists);
  * first data: the viewer holds a recording with data on a timeline;
  * all data: every timeline of the recording reaches the time range that the file's own
    manifest gives (read with ``rerun.chunk.RrdReader``), and the viewer reports nothing left
    loading. Without a manifest: the ranges stopped growing over several rendered frames;
  * loaded: all data, and then two screenshots in a row that (almost) do not differ, so the
    display has settled. This is the number on the last line.
The viewer's state comes from its own ``WebHandle.viewer_state()``, an encoded
``GetViewerStateResponse`` of Rerun's viewer-control API, decoded here without a protobuf library.

The Wasm viewer ingests incoming messages for only ~10 ms per painted frame, and a frame on
SwiftShader is expensive (seconds at 1920x1080 on two busy cores), so the load time grows with the
number of chunks in the file, the window size and the CPU load of the machine: a recording of
thousands of small chunks loads far faster after `rerun rrd optimize --profile live`. The viewer
also writes thousands of DEBUG lines to the console while it compiles its shaders; with DevTools
attached (as Playwright is) each one costs a stack-trace capture that a user without DevTools does
not pay, so ``console.debug`` is silenced.
``--disable-gpu`` switches Chromium to software compositing (WebGL stays on SwiftShader): it renders
the same and ingested about 1.3x faster here. Note that `rerun --serve-web FILE` (rerun 0.46.1)
keeps a core busy for as long as it serves the file, which on two cores competes with the browser.

Every process started here (the Rerun server, Chromium and Playwright's driver) is stopped at the
end, also on error, timeout, Ctrl-C or SIGTERM. Exit status: 0 loaded, 1 not loaded within
--timeout (a screenshot is still written), 2 error.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

# Flags for Debian's Chromium as root without a GPU: WebGL2 through ANGLE on SwiftShader.
# WebGPU finds no adapter here, and the viewer falls back to WebGL by itself.
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # No network but the loopback: the page asks for Google fonts and may send analytics.
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]

# Counts the frames the browser paints, and drops the viewer's flood of DEBUG console lines.
INIT_SCRIPT = """
window.__frames = 0;
(function tick() { window.__frames++; requestAnimationFrame(tick); })();
console.debug = () => {};
"""

PROBE_JS = """() => {
    const center = document.getElementById("center_text");
    const shown = center && center.classList.contains("visible");
    const h = window._handle;
    let state = null, panic = null;
    if (h) {
        if (h.has_panicked()) panic = h.panic_message() || "panic";
        else if (typeof h.viewer_state === "function") state = Array.from(h.viewer_state());
    }
    return {
        started: !!h,
        hasState: !!h && typeof h.viewer_state === "function",
        state: state,
        panic: panic,
        frames: window.__frames || 0,
        centerText: shown ? center.innerText : null,
    };
}"""

# Set the time cursor: an encoded ViewerControlRequest (rerun 0.47's viewer_control.proto, the
# request rerun.Viewer.set_time sends), handed to the web viewer's own control entry point;
# returns why it could not, or "".
SET_TIME_JS = """async (request) => {
    const h = window._handle;
    if (!h || typeof h.viewer_control !== "function") return "error: this viewer has no viewer_control";
    try {
        await h.viewer_control(new Uint8Array(request));  // a Promise in the web viewer
        return "";
    } catch (e) {
        return "error: " + e;
    }
}"""

POLL_S = 2.0  # between two looks at the viewer's state
SETTLE_FRAMES = 5  # without a manifest: ranges unchanged over this many painted frames ...
SETTLE_S = 10.0  # ... and this many seconds
SAME_PIXELS = 0.001  # two screenshots differing in at most this fraction of pixels are "the same"
SCREENSHOT_TIMEOUT_MS = 180_000  # a screenshot waits for a fresh frame, which can take long here


class Interrupted(BaseException):
    """SIGTERM or SIGINT arrived; raised so that every `finally` stops its processes."""


@dataclass
class Progress:
    """What the viewer holds, from one `viewer_state()` call."""

    recordings: dict[str, dict[str, tuple[int, int] | None]] = field(default_factory=dict)
    loading: list[str] = field(default_factory=list)
    views: list[str] = field(default_factory=list)

    def ranges(self) -> dict[str, tuple[int, int] | None]:
        """The timelines of the recording (not blueprint) with the most data."""
        best: dict[str, tuple[int, int] | None] = {}
        for store_id, timelines in self.recordings.items():
            if store_id.startswith("Recording:") and len(timelines) >= len(best):
                best = timelines
        return best


# ---------------------------------------------------------------------------------------------
# Protobuf wire format, just enough to read `GetViewerStateResponse`.


def _pb_fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """Decode one protobuf message into (field number, varint or bytes) pairs, in order."""
    out: list[tuple[int, int | bytes]] = []
    i = 0

    def varint() -> int:
        nonlocal i
        value = shift = 0
        while True:
            byte = buf[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                return value

    while i < len(buf):
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            out.append((number, varint()))
        elif wire == 2:
            size = varint()
            out.append((number, buf[i : i + size]))
            i += size
        elif wire in (1, 5):  # fixed64 / fixed32: not needed, skipped
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
    return out


def _int64(value: int | bytes) -> int:
    assert isinstance(value, int)
    return value - (1 << 64) if value >= 1 << 63 else value


def _text(value: int | bytes) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _sub(value: int | bytes) -> list[tuple[int, int | bytes]]:
    return _pb_fields(value) if isinstance(value, bytes) else []


def parse_viewer_state(buf: bytes) -> Progress:
    """Read recordings (3), views (5) and loading sources (7) out of a `GetViewerStateResponse`.

    `ViewerRecording`: store_id 1, timelines 2. `ViewerTimeline`: timeline 1 (`Timeline`, name 1),
    time_range 3 (`TimeRange`, start 1, end 2; absent while the timeline has no data).
    `ViewerView`: name 3. `ViewerLoadingSource`: name 1, status 2.
    """
    progress = Progress()
    for number, value in _pb_fields(buf):
        if number == 3:
            store_id = ""
            timelines: dict[str, tuple[int, int] | None] = {}
            for n, v in _sub(value):
                if n == 1:
                    store_id = _text(v)
                elif n == 2:
                    name, span = "", None
                    for tn, tv in _sub(v):
                        if tn == 1:
                            name = next((_text(x) for k, x in _sub(tv) if k == 1), "")
                        elif tn == 3:
                            bounds = dict(_sub(tv))
                            span = (_int64(bounds.get(1, 0)), _int64(bounds.get(2, 0)))
                    timelines[name] = span
            progress.recordings[store_id] = timelines
        elif number == 5:
            progress.views.extend(_text(v) for n, v in _sub(value) if n == 3)
        elif number == 7:
            fields = dict(_sub(value))
            progress.loading.append(_text(fields.get(2, fields.get(1, b""))))
    return progress


# ---------------------------------------------------------------------------------------------
# The recording itself.


def expected_ranges(rrd: Path) -> dict[str, tuple[int, int]] | None:
    """Per timeline, the time range of the file's first recording, from its manifest (no data read).

    Uses the private `LazyStore._chunk_index()` of rerun-sdk; None if that is not available.
    """
    try:
        import pyarrow.compute as pc
        from rerun.chunk import RrdReader

        index = RrdReader(rrd).store()._chunk_index().to_arrow()
        ranges: dict[str, tuple[int, int]] = {}
        for name in index.schema.names:
            parts = name.split(":")
            if len(parts) == 2 and parts[1] == "start" and f"{parts[0]}:end" in index.schema.names:
                start = pc.min(index.column(name).cast("int64")).as_py()
                end = pc.max(index.column(f"{parts[0]}:end").cast("int64")).as_py()
                if start is not None and end is not None:
                    ranges[parts[0]] = (int(start), int(end))
        return ranges
    except Exception as exc:
        print(
            f"note: no manifest time ranges ({type(exc).__name__}: {exc}); "
            "judging 'all data' by ranges that stop growing",
            file=sys.stderr,
        )
        return None


def describe(ranges: dict[str, tuple[int, int] | None], expected: dict[str, tuple[int, int]] | None) -> str:
    """Progress per timeline, as a percentage of the file's range where that is known."""
    parts = []
    for name, span in sorted(ranges.items()):
        if span is None:
            parts.append(f"{name} -")
        elif expected and name in expected:
            lo, hi = expected[name]
            parts.append(f"{name} {100.0 * (span[1] - lo) / max(hi - lo, 1):.0f}%")
        else:
            parts.append(f"{name} {span[1] - span[0]}")
    return ", ".join(parts) or "no timelines"


def all_data(progress: Progress, expected: dict[str, tuple[int, int]]) -> bool:
    """Every timeline of the file has arrived up to its last time, and nothing is loading."""
    ranges = progress.ranges()
    for name, (lo, hi) in expected.items():
        span = ranges.get(name)
        if span is None or span[0] > lo or span[1] < hi:
            return False
    return not progress.loading


# ---------------------------------------------------------------------------------------------
# Processes.


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def rerun_cli() -> str:
    """The `rerun` of this interpreter's environment, else the one on PATH."""
    from twin.io.recording import rerun_cli as find

    found = find()
    if not found:
        raise SystemExit("error: no `rerun` CLI found (pip install rerun-sdk)")
    return found


def stop_group(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """SIGTERM the process group of `proc` (started with start_new_session), SIGKILL if needed."""
    if proc.poll() is not None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # children that outlived it
        return
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(grace_s)
            return
        except subprocess.TimeoutExpired:
            continue


def stop_descendants() -> None:
    """Kill whatever this process started and is still running (Chromium, Playwright's driver)."""
    import psutil

    me = psutil.Process()
    for child in me.children(recursive=True):
        with contextlib.suppress(psutil.Error, ProcessLookupError, PermissionError):
            pgid = os.getpgid(child.pid)
            if pgid not in (os.getpgrp(), 0) and pgid == child.pid:
                os.killpg(pgid, signal.SIGKILL)
            else:
                child.kill()


def start_server(rrd: Path, log: io.BufferedWriter) -> tuple[subprocess.Popen[bytes], str]:
    """Serve `rrd` with `rerun --serve-web`; return the process and the URL of the web viewer."""
    grpc_port, web_port = free_port(), free_port()
    cmd = [
        rerun_cli(),
        "--serve-web",
        str(rrd),
        "--bind",
        "127.0.0.1",
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
    ]
    print("server:", " ".join(cmd))
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun exited with {proc.returncode}:\n{Path(log.name).read_text()[-2000:]}")
        try:
            for port in (grpc_port, web_port):
                socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
            break
        except OSError:
            time.sleep(0.2)
    else:
        raise RuntimeError("rerun did not open its ports within 60 s")
    proxy = f"rerun+http://127.0.0.1:{grpc_port}/relay"  # what rerun 0.47 serves (/proxy before)
    return proc, f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"


# ---------------------------------------------------------------------------------------------
# Screenshots.


def pixels_changed(a: bytes, b: bytes) -> float:
    """Fraction of pixels that differ between two PNG screenshots of the same size."""
    import numpy as np
    from PIL import Image

    if a == b:
        return 0.0
    pa = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"), dtype=np.int16)
    pb = np.asarray(Image.open(io.BytesIO(b)).convert("RGB"), dtype=np.int16)
    if pa.shape != pb.shape:
        return 1.0
    return float(np.count_nonzero(np.abs(pa - pb).max(axis=2) > 8)) / (pa.shape[0] * pa.shape[1])


def looks_blank(png: bytes) -> bool:
    import numpy as np
    from PIL import Image

    return float(np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float32).std()) < 2.0


# ---------------------------------------------------------------------------------------------


@dataclass
class Timings:
    started: float | None = None
    first_data: float | None = None
    all_data: float | None = None
    loaded: float | None = None


def _pb_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _pb_field(number: int, payload: bytes | int) -> bytes:
    """One protobuf field: a length-delimited one (bytes) or a varint (int, >= 0)."""
    if isinstance(payload, int):
        return _pb_varint(number << 3) + _pb_varint(payload)
    return _pb_varint(number << 3 | 2) + _pb_varint(len(payload)) + payload


def set_time_request(timeline: str, nanos: int) -> bytes:
    """``ViewerControlRequest{set_time_cursor: SetTimeCursorRequest{timeline: {name},
    time: {time}, play_state: PAUSED}}`` encoded (fields 6; 2, 3, 5; Timeline.name 1,
    TimelineTime.time 1; PLAY_STATE_PAUSED = 1)."""
    inner = _pb_field(2, _pb_field(1, timeline.encode()))
    inner += _pb_field(3, _pb_field(1, nanos))
    inner += _pb_field(5, 1)
    return _pb_field(6, inner)


def set_time(page: Any, timeline: str, seconds: float) -> str:
    """Pause the viewer's time cursor at ``seconds`` on ``timeline`` (a duration timeline counts
    nanoseconds); returns what the viewer's state then says the cursor is."""
    problem = str(page.evaluate(SET_TIME_JS, list(set_time_request(timeline, round(seconds * 1e9)))))
    if problem:
        raise RuntimeError(f"setting the time cursor to {seconds:g} s on {timeline}: {problem}")
    return "set"


def watch(
    page: Any,
    timeout_s: float,
    expected: dict[str, tuple[int, int]] | None,
    t0: float,
    cursor: tuple[str, float] | None = None,
) -> tuple[Timings, bytes | None, str]:
    """Poll the viewer until the recording is shown in full; return timings, last screenshot, status."""
    times = Timings()
    deadline = t0 + timeout_s
    last_print = -1e9
    stable_since: tuple[float, int, dict[str, tuple[int, int] | None]] | None = None
    shot: bytes | None = None
    shot_time = 0.0
    summary = "not started"

    def elapsed() -> float:
        return time.monotonic() - t0

    while time.monotonic() < deadline:
        probe = page.evaluate(PROBE_JS)
        now = elapsed()
        if probe["panic"]:
            raise RuntimeError(f"the viewer crashed: {probe['panic']}")
        if probe["centerText"]:
            raise RuntimeError(f"the viewer shows an error: {' '.join(probe['centerText'].split())}")
        if probe["started"] and times.started is None:
            times.started = now
            print(f"[{now:6.1f} s] viewer started")
        frames = int(probe["frames"])

        if times.all_data is None:
            if probe["started"] and not probe["hasState"]:
                times.all_data = now  # an old viewer without viewer_state(): screenshots decide
            elif probe["state"] is not None:
                progress = parse_viewer_state(bytes(probe["state"]))
                ranges = progress.ranges()
                summary = describe(ranges, expected)
                has_data = any(span is not None for span in ranges.values())
                if expected == {}:  # a recording without timelines: static data only
                    has_data = any(rid.startswith("Recording:") for rid in progress.recordings)
                if times.first_data is None and has_data:
                    times.first_data = now
                    print(f"[{now:6.1f} s] first data; views: {', '.join(progress.views)}")
                if expected:
                    done = all_data(progress, expected)
                else:  # no manifest: the ranges must stop growing for a while
                    if stable_since is None or stable_since[2] != ranges:
                        stable_since = (now, frames, ranges)
                    done = (
                        times.first_data is not None
                        and not progress.loading
                        and now - stable_since[0] >= SETTLE_S
                        and frames - stable_since[1] >= SETTLE_FRAMES
                    )
                if done:
                    times.all_data = now if expected else stable_since[0] if stable_since else now
                    print(f"[{now:6.1f} s] all data in the viewer ({summary})")
                elif now - last_print >= 15.0:
                    last_print = now
                    loading = f", loading: {'; '.join(progress.loading)}" if progress.loading else ""
                    print(f"[{now:6.1f} s] {frames} frames, {summary}{loading}")
            if times.all_data is None:
                time.sleep(POLL_S)
            continue

        # All data is in: the time cursor where it was asked for, then two screenshots in a row
        # that agree.
        if cursor is not None:
            answer = set_time(page, *cursor)
            print(f"[{elapsed():6.1f} s] time cursor at {cursor[1]:g} s on {cursor[0]}: {answer}")
            cursor = None
        taken = elapsed()
        new = page.screenshot(timeout=SCREENSHOT_TIMEOUT_MS)
        if shot is not None:
            changed = pixels_changed(shot, new)
            if changed <= SAME_PIXELS:
                times.loaded = shot_time
                return times, new, f"display settled ({100 * changed:.3f}% pixels changed)"
            print(f"[{elapsed():6.1f} s] display still changing ({100 * changed:.2f}% pixels)")
        shot, shot_time = new, taken
        time.sleep(1.0)

    return times, shot, f"not loaded within {timeout_s:.0f} s ({summary})"


def run(args: argparse.Namespace) -> int:
    from playwright.sync_api import sync_playwright

    t_begin = time.monotonic()
    rrd = Path(args.recording).resolve()
    if not rrd.is_file():
        print(f"error: no such file: {rrd}", file=sys.stderr)
        return 2
    png = Path(args.png) if args.png else rrd.with_suffix(".png")
    expected = expected_ranges(rrd)
    if expected:
        print("file's time ranges:", ", ".join(f"{k} {v[0]}..{v[1]}" for k, v in sorted(expected.items())))

    with (
        tempfile.TemporaryDirectory(prefix="view_recording_") as tmp,
        open(Path(tmp) / "rerun.log", "wb") as log,
    ):
        server: subprocess.Popen[bytes] | None = None
        try:
            server, url = start_server(rrd, log)
            print("open:", url)
            flags = [*CHROMIUM_FLAGS, *(["--disable-gpu"] if args.disable_gpu else [])]
            print("chromium:", args.chromium, " ".join(flags))
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=args.chromium, args=flags, headless=True, chromium_sandbox=False
                )
                try:
                    page = browser.new_page(viewport={"width": args.width, "height": args.height})
                    page.set_default_timeout(SCREENSHOT_TIMEOUT_MS)
                    page.add_init_script(INIT_SCRIPT)
                    errors: list[str] = []
                    page.on("pageerror", lambda exc: errors.append(str(exc)))
                    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                    t0 = time.monotonic()
                    page.goto(url, wait_until="commit")
                    try:
                        cursor = (args.timeline, args.time) if args.time is not None else None
                        times, shot, status = watch(page, args.timeout, expected, t0, cursor)
                    except Exception:
                        # The page asks for Google fonts, which the resolver rules refuse: no error here.
                        for line in [e for e in errors if "ERR_NAME_NOT_RESOLVED" not in e][-5:]:
                            print("console error:", line[:300], file=sys.stderr)
                        raise
                    if shot is None or times.loaded is None:
                        shot = page.screenshot(timeout=SCREENSHOT_TIMEOUT_MS)
                finally:
                    watchdog = threading.Timer(30.0, stop_descendants)  # if Chromium does not close
                    watchdog.start()
                    with contextlib.suppress(Exception):
                        browser.close()
                    watchdog.cancel()
        finally:
            if server is not None:
                stop_group(server)
            stop_descendants()

    png.parent.mkdir(parents=True, exist_ok=True)
    png.write_bytes(shot)
    total = time.monotonic() - t_begin

    def fmt(t: float | None) -> str:
        return "-" if t is None else f"{t:.1f} s"

    print(
        f"from page open: viewer started {fmt(times.started)}, first data {fmt(times.first_data)}, "
        f"all data {fmt(times.all_data)}, loaded {fmt(times.loaded)}; {status}; total {total:.1f} s"
    )
    if looks_blank(shot):
        print("warning: the screenshot is (nearly) uniform: nothing rendered?", file=sys.stderr)
    size = f"({args.width}x{args.height})"
    if times.loaded is None:
        print(f"NOT loaded in {args.timeout:.0f} s {size} -> {png}")
        return 1
    print(f"loaded in {times.loaded:.1f} s {size} -> {png}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recording", help="the .rrd file to open")
    parser.add_argument("--png", help="where to write the screenshot (default: RECORDING with .png)")
    parser.add_argument("--width", type=int, default=1920, help="viewport width in CSS pixels")
    parser.add_argument("--height", type=int, default=1080, help="viewport height in CSS pixels")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds from page open to give up")
    parser.add_argument("--chromium", default="/usr/bin/chromium", help="the Chromium executable")
    parser.add_argument(
        "--disable-gpu", action="store_true", help="software compositing in Chromium (WebGL stays on)"
    )
    parser.add_argument("--time", type=float, help="seconds on the timeline to set the time cursor to")
    parser.add_argument("--timeline", default="sim_time", help="the timeline of --time (default sim_time)")
    args = parser.parse_args(argv)

    def interrupted(signum: int, _frame: FrameType | None) -> None:
        raise Interrupted(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, interrupted)
    signal.signal(signal.SIGINT, interrupted)
    try:
        return run(args)
    except Interrupted as exc:
        print(f"interrupted by {exc}", file=sys.stderr)
        return 130
    except Exception as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
