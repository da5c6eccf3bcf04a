"""report/index.html: an offline page (only files beside it, no script, no web fonts) that headless Chromium
loads: the video's metadata (its duration = frames / camera rate), the poster and every plot.

The browser test drives Debian's ``chromium`` over the DevTools protocol (``--remote-debugging-port`` and a
websocket) and skips when chromium is not installed. ``KEYSERVO_SCREENSHOT=PATH`` also saves its screenshot
(palette PNG) there: that is how ``docs/report_screenshot.png`` is made.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import time
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

import pytest

from common.mcap_io import read_metadata
from keyservo.evaluate.report import summary_rows
from tests.recorded_runs import inpainted_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PLOTS = ["error_norm.png", "keypoint_trajectories.png", "feature_errors.png"]
PAGE_CHECK = """(async () => {
  const v = document.querySelector('video');
  let error = null;
  if (v.readyState < 1) await new Promise(done => {
    v.addEventListener('loadedmetadata', done, {once: true});
    v.addEventListener('error', () => { error = v.error ? v.error.code + ': ' + v.error.message : 'error'; done(); },
                       {once: true});
  });
  const imgs = [...document.images];
  await Promise.all(imgs.map(i => i.complete ? null : new Promise(r => { i.onload = i.onerror = r; })));
  const poster = await new Promise(r => { const p = new Image(); p.onload = () => r(p.naturalWidth);
                                          p.onerror = () => r(0); p.src = v.poster; });
  return {error, readyState: v.readyState, duration: v.duration, width: v.videoWidth, height: v.videoHeight,
          poster, images: imgs.map(i => ({src: i.getAttribute('src'), complete: i.complete, width: i.naturalWidth}))};
})()"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return inpainted_run(tmp_path_factory)


class _Refs(HTMLParser):
    """Every tag and the URL-valued attributes of the page."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.cells: list[str] = []
        self._in_td = False

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        self._in_td = tag == "td"

    def handle_endtag(self, tag):
        self._in_td = False if tag == "td" else self._in_td

    def handle_data(self, data):
        if self._in_td:
            self.cells.append(data)


def test_page_uses_only_files_beside_it(run_dir):
    report = run_dir / "report"
    text = (report / "index.html").read_text()
    page = _Refs()
    page.feed(text)
    names = [t for t, _ in page.tags]
    assert "script" not in names and "link" not in names and "@font-face" not in text and "http" not in text
    refs = [v for _, a in page.tags for k, v in a.items() if k in ("src", "href", "poster") and v]
    assert refs and all((report / r).is_file() for r in refs), refs
    (video,) = [a for t, a in page.tags if t == "video"]
    assert video["src"] == "run.mp4" and video["poster"] == "poster.jpg" and "controls" in video
    assert [a["src"] for t, a in page.tags if t == "img"] == PLOTS
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = summary_rows(summary)
    assert page.cells == [c for row in rows for c in row]        # the summary table, field by field


class DevTools:
    """A headless chromium and a DevTools websocket to its first page; a context manager."""

    def __init__(self, user_dir: Path) -> None:
        from websockets.sync.client import connect
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--mute-audio",
             "--remote-debugging-port=0", f"--user-data-dir={user_dir}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = user_dir / "DevToolsActivePort"
        deadline = time.monotonic() + 30
        while not (port_file.is_file() and len(port_file.read_text().split()) >= 2):
            assert time.monotonic() < deadline and self.proc.poll() is None, "chromium did not start"
            time.sleep(0.05)
        port = int(port_file.read_text().split()[0])
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10))
        url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
        self.ws = connect(url, max_size=None, open_timeout=10).__enter__()
        self.events: list[dict] = []
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            m = json.loads(self.ws.recv(timeout=60))
            if m.get("id") == self._id:
                assert "error" not in m, m["error"]
                return m["result"]
            self.events.append(m)

    def wait_event(self, method: str) -> None:
        while not any(e.get("method") == method for e in self.events):
            self.events.append(json.loads(self.ws.recv(timeout=60)))

    def __enter__(self) -> DevTools:
        return self

    def __exit__(self, *exc: object) -> None:
        self.ws.__exit__(None, None, None)
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install -y chromium)")
def test_headless_chromium_loads_the_video_and_every_image(run_dir, tmp_path):
    summary = json.loads((run_dir / "summary.json").read_text())
    rate = 1 / float(read_metadata(run_dir / "session.mcap")["dt"])       # the camera's rate
    with DevTools(tmp_path / "chromium") as browser:
        browser.call("Emulation.setDeviceMetricsOverride", width=1000, height=900, deviceScaleFactor=1,
                     mobile=False)
        browser.call("Page.enable")
        browser.call("Network.enable")
        browser.call("Page.navigate", url=(run_dir / "report" / "index.html").as_uri())
        browser.wait_event("Page.loadEventFired")
        got = browser.call("Runtime.evaluate", expression=PAGE_CHECK, awaitPromise=True,
                           returnByValue=True)["result"]["value"]
        shot = base64.b64decode(browser.call("Page.captureScreenshot", format="png")["data"])
    assert got["error"] is None and got["readyState"] >= 1, got            # loadedmetadata fired
    assert got["duration"] == pytest.approx(summary["frames"] / rate, abs=0.5 / rate)
    assert (got["width"], got["height"]) == (960, 480)
    assert got["poster"] == 960
    assert [i["src"] for i in got["images"]] == PLOTS
    assert all(i["complete"] and i["width"] > 0 for i in got["images"]), got["images"]
    urls = [e["params"]["request"]["url"] for e in browser.events if e.get("method") == "Network.requestWillBeSent"]
    assert urls and all(u.startswith(("file:", "data:")) for u in urls), urls      # nothing from the network
    from PIL import Image
    img = Image.open(io.BytesIO(shot))
    assert img.size == (1000, 900) and len(img.convert("L").getcolors(1 << 16) or range(1000)) > 50
    if out := os.environ.get("KEYSERVO_SCREENSHOT"):
        img.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(out, optimize=True)
