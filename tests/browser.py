"""Open a self-contained HTML file in a real headless chromium and report what it shows.

Tests of the calibration report call ``inspect_page(html, screenshot)`` and check the returned
``PageReport``: no console errors, every figure decoded and not blank, the tables present with
their headers and rows, and a screenshot to look at when a check fails.

How it talks to the browser: chromium is started with ``--remote-debugging-pipe`` and speaks the
Chrome DevTools Protocol (CDP) over two pipes. It reads commands from its file descriptor 3 and
writes replies and events to its descriptor 4; every message is one JSON object followed by a NUL
byte. A command is ``{"id": n, "method": "Domain.method", "params": {...}}``, plus a ``sessionId``
to address one page (a session comes from ``Target.attachToTarget`` with ``flatten``); its reply
carries the same ``id`` and a ``result`` or an ``error``. Events (``{"method": ..., "params":
...}``, no ``id``) arrive in between and are kept in order: console calls
(``Runtime.consoleAPICalled``), uncaught exceptions (``Runtime.exceptionThrown``), browser log
entries such as failed resource loads (``Log.entryAdded``) and ``Page.loadEventFired``.

Why not selenium or playwright: both need a Python package and a driver or browser build of their
own, downloaded at install time. This module needs only the standard library and the
distribution's chromium (Debian: ``apt-get install chromium``), so it works offline and in CI
with nothing else to install.
"""

from __future__ import annotations

import base64
import json
import math
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

INSTALL_COMMAND = "apt-get update && apt-get install -y --no-install-recommends chromium"
BROWSER_ENV_VAR = "SHADOWFIT_CHROMIUM"
BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome")

VIEWPORT_WIDTH = 1280
VIEWPORT_HEIGHT = 2000
# Chromium cannot capture one image taller than its largest texture; longer pages are cut here.
MAX_SCREENSHOT_HEIGHT = 16384
SHUTDOWN_TIMEOUT_S = 5.0
STDERR_TAIL_CHARS = 2000

# Root in a container: no sandbox (it needs user namespaces), no GPU, /tmp instead of a small
# /dev/shm, and none of the first-run, sync or update traffic that would try to reach a network.
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-extensions",
    "--disable-sync",
    "--hide-scrollbars",
    "--mute-audio",
    "--force-device-scale-factor=1",
    f"--window-size={VIEWPORT_WIDTH},{VIEWPORT_HEIGHT}",
    "--remote-debugging-pipe",
)

# Chromium reads fd 3 and writes fd 4. subprocess cannot renumber descriptors other than 0-2, so
# the pipes are handed over as stdin and stdout and this shell moves them to 3 and 4 before it
# becomes chromium (exec: no extra process is left).
MOVE_PIPES_TO_FD_3_AND_4 = 'exec "$@" 3<&0 4>&1 </dev/null >/dev/null'

# Runs in the page (Runtime.evaluate, awaitPromise). Waits for every <img> to load and decode,
# then draws each decoded image into a canvas, at most MAX_SIDE pixels a side with nearest-pixel
# sampling (no blended colours), and counts its distinct RGBA values (up to MAX_COLOURS) and the
# standard deviation of its luminance (Rec. 709 weights on the 0-255 RGB values, alpha ignored).
# A blank figure has one colour and zero deviation.
MEASURE_PAGE_SCRIPT = r"""
(async () => {
  const MAX_SIDE = 128, MAX_COLOURS = 4096;
  const text = (el) => (el ? el.textContent.replace(/\s+/g, " ").trim() : null);

  async function decodes(img) {
    if (img.loading === "lazy") img.loading = "eager";  // a lazy image below the fold never loads
    try { await img.decode(); return true; } catch (e) { return false; }
  }

  function pixelStatistics(img) {
    const scale = Math.min(1, MAX_SIDE / Math.max(img.naturalWidth, img.naturalHeight));
    const width = Math.max(1, Math.round(img.naturalWidth * scale));
    const height = Math.max(1, Math.round(img.naturalHeight * scale));
    const canvas = document.createElement("canvas");
    canvas.width = width;
    canvas.height = height;
    const context = canvas.getContext("2d", {willReadFrequently: true});
    context.imageSmoothingEnabled = false;
    context.drawImage(img, 0, 0, width, height);
    const rgba = context.getImageData(0, 0, width, height).data;
    const colours = new Set();
    const packed = new Uint32Array(rgba.buffer);
    const luminance = new Float64Array(packed.length);
    for (let i = 0; i < packed.length; i++) {
      if (colours.size < MAX_COLOURS) colours.add(packed[i]);
      luminance[i] = 0.2126 * rgba[4 * i] + 0.7152 * rgba[4 * i + 1] + 0.0722 * rgba[4 * i + 2];
    }
    const mean = luminance.reduce((a, b) => a + b, 0) / luminance.length;
    const variance = luminance.reduce((a, b) => a + (b - mean) ** 2, 0) / luminance.length;
    return {distinct_colours: colours.size, luminance_std: Math.sqrt(variance)};
  }

  async function describeImage(img) {
    const decoded = await decodes(img);
    const report = {
      alt: img.getAttribute("alt"), complete: img.complete, decoded: decoded,
      natural_width: img.naturalWidth, natural_height: img.naturalHeight,
      distinct_colours: null, luminance_std: null, pixel_read_error: null,
    };
    if (decoded && img.naturalWidth > 0) {
      try { Object.assign(report, pixelStatistics(img)); }
      catch (e) { report.pixel_read_error = String(e); }  // e.g. a cross-origin (tainted) image
    }
    return report;
  }

  function describeTable(table) {
    const isHeaderRow = (row) => row.parentElement.tagName === "THEAD" ||
      (row.cells.length > 0 && Array.from(row.cells).every((cell) => cell.tagName === "TH"));
    const rows = Array.from(table.rows);
    return {
      id: table.id || null,
      caption: text(table.caption),
      headers: rows.filter(isHeaderRow).flatMap((row) => Array.from(row.cells, text)),
      rows: rows.filter((row) => !isHeaderRow(row)).map((row) => Array.from(row.cells, text)),
    };
  }

  return {
    title: document.title,
    images: await Promise.all(Array.from(document.images, describeImage)),
    tables: Array.from(document.querySelectorAll("table"), describeTable),
  };
})()
"""


class ChromiumNotFound(RuntimeError):
    """No chromium to drive: the message says how to install one."""


class BrowserError(RuntimeError):
    """Chromium failed to start, exited, or answered a command with an error."""


class BrowserTimeout(BrowserError, TimeoutError):
    """Chromium did not answer within the time given to ``inspect_page``."""


@dataclass
class PageReport:
    """What chromium saw on one HTML page.

    console_errors: console.error calls, uncaught exceptions and browser log entries of level
        "error" (such as a failed resource load), each as "<source>: <text>".
    console_messages: every console call, exception and log entry, each as
        "[<level>] <source>: <text>".
    images: per <img>, in document order: alt, complete, decoded (img.decode() resolved),
        natural_width, natural_height, and for a decoded image distinct_colours (distinct RGBA
        values in a read of at most 128x128 pixels, capped at 4096) and luminance_std (0-255
        scale); a blank image has distinct_colours == 1. pixel_read_error is set when the canvas
        read was refused (then both statistics are None).
    tables: per <table>: id, caption (the <caption> text), headers (texts of the header cells:
        rows in <thead> or made only of <th>) and rows (the other rows, as lists of cell texts).
    title: document.title.
    screenshot_path: the PNG written, the whole page (at least 1280x2000 CSS pixels).
    """

    console_errors: list[str]
    console_messages: list[str]
    images: list[dict]
    tables: list[dict]
    title: str
    screenshot_path: Path


def find_chromium() -> str | None:
    """The chromium executable to drive, or None.

    $SHADOWFIT_CHROMIUM (a path or a name on PATH) when set, else the first of chromium (Debian's
    package), chromium-browser and google-chrome on PATH. A set variable that names nothing
    executable gives None rather than a silent fallback to another browser.
    """
    chosen = os.environ.get(BROWSER_ENV_VAR)
    if chosen:
        return shutil.which(chosen)
    return next(filter(None, map(shutil.which, BROWSER_NAMES)), None)


def chromium_not_found_message() -> str:
    """Where find_chromium looked, and the command that installs chromium."""
    chosen = os.environ.get(BROWSER_ENV_VAR)
    if chosen:
        looked_for = f"${BROWSER_ENV_VAR}={chosen!r}"
    else:
        looked_for = f"{', '.join(BROWSER_NAMES)} on PATH (or set ${BROWSER_ENV_VAR})"
    return f"no chromium found (looked for {looked_for}); install it as root with: {INSTALL_COMMAND}"


def inspect_page(html_path, screenshot_path, timeout_s: float = 60) -> PageReport:
    """Load ``html_path`` in headless chromium, measure its images and tables, write a screenshot.

    Waits for the load event and for every image to decode. Raises ChromiumNotFound without a
    browser, BrowserTimeout when the whole inspection takes longer than ``timeout_s`` seconds, and
    BrowserError (with the end of chromium's stderr) when chromium fails. The browser is killed
    and its temporary profile removed in every case.
    """
    html_path = Path(html_path).resolve(strict=True)
    screenshot_path = Path(screenshot_path)
    chromium = find_chromium()
    if chromium is None:
        raise ChromiumNotFound(chromium_not_found_message())
    with _Browser(chromium, deadline=time.monotonic() + timeout_s) as browser:
        session = browser.open_page()
        browser.navigate(session, html_path.as_uri())
        page = browser.evaluate(session, MEASURE_PAGE_SCRIPT)
        screenshot_path.write_bytes(browser.screenshot(session))
        events = list(browser.events)
    messages = [message for message in map(_console_message, events) if message is not None]
    return PageReport(
        console_errors=[f"{source}: {text}" for level, source, text in messages if level == "error"],
        console_messages=[f"[{level}] {source}: {text}" for level, source, text in messages],
        images=page["images"],
        tables=page["tables"],
        title=page["title"],
        screenshot_path=screenshot_path,
    )


def _console_message(event: dict) -> tuple[str, str, str] | None:
    """(level, source, text) of a console, exception or log event; None for other events."""
    method, params = event.get("method"), event.get("params", {})
    if method == "Runtime.consoleAPICalled":
        level = "error" if params["type"] in ("error", "assert") else params["type"]
        return level, f"console.{params['type']}", " ".join(map(_remote_object_text, params["args"]))
    if method == "Runtime.exceptionThrown":
        details = params["exceptionDetails"]  # its "text" is only "Uncaught"; the exception has the message
        return "error", "uncaught exception", details.get("exception", {}).get("description", details["text"])
    if method == "Log.entryAdded":
        entry = params["entry"]
        location = f" ({entry['url']})" if entry.get("url") else ""
        return entry["level"], f"log ({entry['source']})", entry["text"] + location
    return None


def _remote_object_text(value: dict) -> str:
    """The text of one console argument (a CDP RemoteObject)."""
    if "value" in value:
        return value["value"] if isinstance(value["value"], str) else json.dumps(value["value"])
    return value.get("unserializableValue") or value.get("description") or value["type"]


def _screenshot_clip(layout_metrics: dict) -> dict:
    """The whole page, at least the viewport, at most MAX_SCREENSHOT_HEIGHT tall."""
    content = layout_metrics["cssContentSize"]
    return {
        "x": 0,
        "y": 0,
        "width": max(VIEWPORT_WIDTH, math.ceil(content["width"])),
        "height": min(MAX_SCREENSHOT_HEIGHT, max(VIEWPORT_HEIGHT, math.ceil(content["height"]))),
        "scale": 1,
    }


class _Browser:
    """One chromium process and its CDP pipes, for ``with``: started on entry, killed on exit."""

    def __init__(self, executable: str, deadline: float):
        self.executable = executable
        self.deadline = deadline
        self.events: list[dict] = []
        self._next_id = 0
        self._unread = bytearray()

    def __enter__(self) -> _Browser:
        self.profile_dir = Path(tempfile.mkdtemp(prefix="shadowfit-chromium-"))
        self._stderr_path = self.profile_dir / "stderr.log"
        try:
            self._start()
        except BaseException:
            shutil.rmtree(self.profile_dir, ignore_errors=True)
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        try:
            self._stop()
        finally:
            os.close(self._to_browser)
            os.close(self._from_browser)
            # Chromium's helpers can still be writing to the profile for a moment after the kill.
            shutil.rmtree(self.profile_dir, ignore_errors=True)

    def _start(self) -> None:
        commands_read, self._to_browser = os.pipe()
        self._from_browser, replies_write = os.pipe()
        try:
            with open(self._stderr_path, "ab") as stderr:
                self.process = subprocess.Popen(
                    ["/bin/sh", "-c", MOVE_PIPES_TO_FD_3_AND_4, "sh", self.executable, *CHROMIUM_FLAGS,
                     f"--user-data-dir={self.profile_dir / 'profile'}", "about:blank"],
                    stdin=commands_read,
                    stdout=replies_write,
                    stderr=stderr,
                    start_new_session=True,  # its own process group, so that all its helpers are killed
                )
        except BaseException:
            os.close(self._to_browser)
            os.close(self._from_browser)
            raise
        finally:
            os.close(commands_read)  # the child holds its own copies; ours would hide its exit
            os.close(replies_write)

    def _stop(self) -> None:
        """Ask chromium to close, then kill its process group whatever it answered."""
        try:
            if self.process.poll() is None:
                self.deadline = time.monotonic() + SHUTDOWN_TIMEOUT_S
                self.command("Browser.close")
                self.process.wait(timeout=SHUTDOWN_TIMEOUT_S)
        except (BrowserError, subprocess.TimeoutExpired):
            pass  # killed below
        finally:
            try:
                os.killpg(self.process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass  # the group has already gone
            self.process.wait()

    def open_page(self) -> str:
        """A new page with the report's viewport and its Runtime, Log and Page events on; its session id."""
        target = self.command("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.command("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Runtime", "Log", "Page"):
            self.command(f"{domain}.enable", session=session)
        self.command(
            "Emulation.setDeviceMetricsOverride",
            {"width": VIEWPORT_WIDTH, "height": VIEWPORT_HEIGHT, "deviceScaleFactor": 1, "mobile": False},
            session=session,
        )
        return session

    def navigate(self, session: str, url: str) -> None:
        """Go to ``url`` and wait for its load event."""
        started = self.command("Page.navigate", {"url": url}, session=session)
        if "errorText" in started:
            raise self._error(f"navigation to {url} failed: {started['errorText']}")
        self.wait_for_event("Page.loadEventFired", session)

    def evaluate(self, session: str, expression: str):
        """The value of a JavaScript expression in the page, after its promise settles."""
        result = self.command(
            "Runtime.evaluate",
            {"expression": expression, "awaitPromise": True, "returnByValue": True},
            session=session,
        )
        if "exceptionDetails" in result:
            raise self._error(f"page script failed: {json.dumps(result['exceptionDetails'])[:STDERR_TAIL_CHARS]}")
        return result["result"]["value"]

    def screenshot(self, session: str) -> bytes:
        """A PNG of the whole page."""
        clip = _screenshot_clip(self.command("Page.getLayoutMetrics", session=session))
        shot = self.command(
            "Page.captureScreenshot",
            {"format": "png", "captureBeyondViewport": True, "clip": clip},
            session=session,
        )
        return base64.b64decode(shot["data"])

    def command(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send one CDP command and return its result; events read meanwhile go to ``events``."""
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        self._send(json.dumps(message).encode() + b"\0")
        while True:
            reply = self._receive(f"the reply to {method}")
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise self._error(f"{method} failed: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def wait_for_event(self, method: str, session: str) -> dict:
        """The first event ``method`` of ``session``, received already or read now."""
        def is_wanted(event: dict) -> bool:
            return event.get("method") == method and event.get("sessionId") == session

        seen = next(filter(is_wanted, self.events), None)
        while seen is None:
            event = self._receive(f"the event {method}")
            self.events.append(event)
            seen = event if is_wanted(event) else None
        return seen

    def _send(self, data: bytes) -> None:
        try:
            while data:
                data = data[os.write(self._to_browser, data):]
        except BrokenPipeError:
            raise self._error("chromium exited (its command pipe is closed)") from None

    def _receive(self, awaited: str) -> dict:
        """The next message from chromium; BrowserTimeout past the deadline."""
        while b"\0" not in self._unread:
            remaining = self.deadline - time.monotonic()
            readable, _, _ = select.select([self._from_browser], [], [], max(0.0, remaining))
            if not readable:
                raise self._error(f"timed out waiting for {awaited}", BrowserTimeout)
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise self._error(f"chromium exited while waiting for {awaited}")
            self._unread += chunk
        end = self._unread.index(b"\0")
        message = json.loads(self._unread[:end])
        del self._unread[: end + 1]
        return message

    def _error(self, what: str, kind: type[BrowserError] = BrowserError) -> BrowserError:
        """An exception that says ``what`` and ends with chromium's last stderr lines."""
        lines = self._stderr_path.read_text(errors="replace").splitlines(keepends=True)
        tail = "".join(line for line in lines if ":ERROR:dbus/" not in line)[-STDERR_TAIL_CHARS:]
        return kind(f"{what}\n--- end of chromium's stderr ({self.executable}), D-Bus complaints left out ---\n{tail}")
