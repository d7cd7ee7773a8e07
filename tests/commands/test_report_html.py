"""``mtf-grasp report --html``: the page of a run and of a grid, escaped, and as headless Chromium renders it."""

from __future__ import annotations

import base64
import fcntl
import html
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from mtf_grasp_app.commands import main
from mtf_grasp_app.commands.report import write_report
from mtf_grasp_app.commands.report.html import markdown_to_html
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, save_model
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.settings import load_settings
from tests.commands.test_report import make_run

CHROMIUM = Path("/usr/bin/chromium")
# What Chromium needs to run headless as root in a container, with nothing fetched from the network.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars", "--remote-debugging-pipe")
HOSTILE = '<img src=x onerror="document.title=1">'


class Chromium:
    """Headless Chromium driven over the DevTools protocol on ``--remote-debugging-pipe`` (fds 3 and 4).

    Records every console error, uncaught exception and error log entry (a blocked or failed load
    among them) of the page it opens.
    """

    def __init__(self, timeout: float = 60.0) -> None:
        self.timeout = timeout
        self.errors: list[str] = []
        self._next_id = 0
        self._buffer = b""
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-profile-")
        to_browser_read, self._to_browser = os.pipe()
        self._from_browser, from_browser_write = os.pipe()

        def pipes_at_3_and_4() -> None:  # in the child: above 10 first, so no dup2 overwrites the other pipe
            high_read = fcntl.fcntl(to_browser_read, fcntl.F_DUPFD, 10)
            high_write = fcntl.fcntl(from_browser_write, fcntl.F_DUPFD, 10)
            os.dup2(high_read, 3)
            os.dup2(high_write, 4)

        self.process = subprocess.Popen(
            [str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={self._profile.name}", "about:blank"],
            preexec_fn=pipes_at_3_and_4, pass_fds=(3, 4), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        os.close(to_browser_read)
        os.close(from_browser_write)
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=True)

    def _send(self, method: str, params: dict[str, Any] | None, session: bool) -> int:
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        return self._next_id

    def _receive(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._from_browser], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(self._from_browser, 1 << 20) if ready else b""
            if not chunk:
                raise TimeoutError("Chromium did not answer (closed its pipe or timed out)")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        message = json.loads(raw)
        self._record(message)
        return message

    def _record(self, message: dict[str, Any]) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            self.errors.append(f"console: {[a.get('value', a.get('description')) for a in params['args']]}")
        elif method == "Runtime.exceptionThrown":
            self.errors.append(f"exception: {params['exceptionDetails'].get('text')}")
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            self.errors.append(f"log ({params['entry'].get('source')}): {params['entry'].get('text')}")

    def call(self, method: str, params: dict[str, Any] | None = None, session: bool = False) -> dict[str, Any]:
        """Send one command and return its result, recording the events that come before it."""
        sent = self._send(method, params, session)
        deadline = time.monotonic() + self.timeout
        while True:
            message = self._receive(deadline)
            if message.get("id") == sent:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})

    def open(self, path: Path, width: int = 1280, height: int = 900) -> None:
        """Load ``path`` at a ``width`` x ``height`` viewport and wait for its load event."""
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=True)
        self._send("Page.navigate", {"url": path.resolve().as_uri()}, session=True)
        deadline = time.monotonic() + self.timeout
        while self._receive(deadline).get("method") != "Page.loadEventFired":
            pass

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=True)
        return result["result"].get("value")

    def screenshot(self, full_page: bool = False) -> np.ndarray:
        """The viewport (or the whole page) as a BGR image."""
        params: dict[str, Any] = {"format": "png"}
        if full_page:
            size = self.call("Page.getLayoutMetrics", session=True)["cssContentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        data = base64.b64decode(self.call("Page.captureScreenshot", params, session=True)["data"])
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)

    def close(self) -> None:
        """Close the browser (killed if it does not exit) and remove its profile."""
        try:
            self._send("Browser.close", None, session=False)
            self.process.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.process.kill()
            self.process.wait(timeout=10)
        finally:
            os.close(self._to_browser)
            os.close(self._from_browser)
            self._profile.cleanup()


@pytest.fixture()
def chromium():
    if not CHROMIUM.is_file() or shutil.which(str(CHROMIUM)) is None:
        pytest.skip(f"headless Chromium not found at {CHROMIUM} (Debian: apt-get install chromium)")
    browser = Chromium()
    try:
        yield browser
    finally:
        browser.close()


def job(pid, phase, worker, start, end):
    return {"partition-id": pid, "phase": phase, "worker": worker, "start": start, "end": end, "seconds": end - start}


def make_full_run(root: Path, name: str, data_dir: Path, accuracy: float = 0.625, strategy: str = "mtf-avg",
                  seed: int = 0) -> Path:
    """A run folder as a 4-robot MTF run writes it: ranking, rounds with bytes and timeline, hostile strings."""
    per_robot = {"0": 0.75, "1": 0.5, "2": 0.25, "3": 0.125}
    make_run(root, name, strategy, "quantity", seed, accuracy, beta=0.8, per_robot=per_robot, robots=4,
             rounds=(0.25, 0.5), extra={"data-dir": str(data_dir), "test-fraction": 0.25})
    path = root / name / "results.json"
    data = json.loads(path.read_text())
    # IS = 0.5 DDS + 0.5 DQS, DQS = samples / 9; R3 joins R1's group, R4 R2's
    data["ranking"] = [{"partition-id": pid, "num-examples": n, "dds": dds, "dqs": n / 9,
                        "importance": 0.5 * (dds + n / 9), "tier": "top" if pid < 2 else "low",
                        "group": str(pid if pid < 2 else pid - 2)}
                       for pid, n, dds in ((0, 9, 3.5), (1, 8, 3.0), (2, 3, 1.5), (3, 1, 1.0))]
    data["rounds"][0]["timeline"] = [job(0, "top", 11, 0.0, 2.0), job(1, "top", 22, 0.0, 2.5),
                                     job(0, "own", 11, 2.0, 6.0), job(2, "member", 22, 2.5, 6.5)]
    data["rounds"][1]["timeline"] = [job(0, "top", 11, 10.0, 12.0), job(3, "member", 22, 12.0, 15.0)]
    data["final"]["per-robot-accuracy"][HOSTILE] = 0.0  # robots name themselves: never markup
    data["config"][HOSTILE] = "<script>document.title='x'</script>"  # a key no setting has, shown as recorded
    path.write_text(json.dumps(data))
    return root / name


def save_run_model(run_folder: Path) -> Path:
    """An untrained grconvnet-lite as the run's model.pt, written as a federated run writes it."""
    config = json.loads((run_folder / "results.json").read_text())["config"]
    settings = load_settings({k: v for k, v in config.items() if k != HOSTILE}, check_paths=False)
    torch.manual_seed(0)
    model = build_model(settings.model)
    return save_model(run_folder / MODEL_FILE, model.state_dict(), settings.to_run_config(),
                      input_crop_size=settings.data.input_crop_size)


@pytest.fixture()
def run_folder(tmp_path, tiny_synthetic):
    return make_full_run(tmp_path / "runs", "q08-mtf-avg-s0", tiny_synthetic)


def _page(out: Path) -> str:
    return (out / "report.html").read_text()


def test_markdown_tables_become_escaped_html_tables():
    converted = markdown_to_html("| a | b<i> |\n|---|---|\n| 1 | 2 |\n\nplain & text")
    assert converted == ("<table><thead><tr><th>a</th><th>b&lt;i&gt;</th></tr></thead><tbody><tr><td>1</td><td>2</td>"
                    "</tr></tbody></table>\n<p>plain &amp; text</p>")


def test_a_run_without_its_model_says_so_in_one_line(run_folder, tmp_path):
    written = write_report(run_folder, tmp_path / "rep", partition_plot=False, html=True)
    page = _page(tmp_path / "rep")
    assert written["html"] == tmp_path / "rep" / "report.html"
    assert page.count("No model.pt in the run folder, so no worst cases are drawn.") == 1
    # the run's figures: final accuracy, the robots and their tiers, DDS / DQS / IS, the timeline
    assert "final grasp accuracy <b>62.5 %</b> after 2 of 2 rounds; 4 robots, 2 top-level" in page
    assert "<td>R1</td><td>0</td><td>9</td><td>3.500</td><td>1.000</td><td>2.250</td><td>top</td><td>R1</td>" in page
    assert "<td>R4</td><td>3</td><td>1</td><td>1.000</td><td>0.111</td><td>0.556</td><td>low</td><td>R2</td>" in page
    assert "<p>2 workers.</p>" in page
    # nothing from the results file is markup, and the page fetches nothing
    assert HOSTILE not in page and "<script" not in page
    assert html.escape(HOSTILE) in page
    assert 'src="data:image/png;base64,' in page and "http://" not in page and "https://" not in page


def test_a_grid_page_has_the_tables_and_a_link_to_each_run(tmp_path, tiny_synthetic):
    root = tmp_path / "grid"
    make_full_run(root, "q08-fedavg-s0", tiny_synthetic, accuracy=0.5, strategy="fedavg")
    make_full_run(root, "q08-mtf-avg-s0", tiny_synthetic, accuracy=0.625)
    write_report(root, tmp_path / "rep", plots=False, html=True, worst=0)
    page = _page(tmp_path / "rep")
    assert "2 runs, 2 completed; best final grasp accuracy <b>62.5 %</b> (MTF-Grasp-Avg, q08-mtf-avg-s0)." in page
    assert "<h3>Table II — quantity skew β</h3>" in page
    assert "<td>MTF-Grasp-Avg</td><td>62.5 (n=1)</td>" in page
    for index, name in enumerate(("q08-fedavg-s0", "q08-mtf-avg-s0"), start=1):
        assert f'<a href="#run-{index}-{name}">' in page and f'<section id="run-{index}-{name}">' in page
    assert page.count("Not drawn (--worst 0).") == 2


@pytest.mark.slow
def test_the_page_renders_in_headless_chromium(run_folder, tmp_path, chromium):
    # Prepare: the run's model, so the page draws its worst held-out images
    save_run_model(run_folder)
    out = tmp_path / "rep"

    # Execute: the command as a user runs it, then the page in the browser
    assert main(["report", str(run_folder), "--html", "--no-partition-plot", "--worst", "3", "--out", str(out)]) == 0
    chromium.open(out / "report.html")
    text = chromium.evaluate("document.body.innerText")  # what is shown
    all_text = chromium.evaluate("document.body.textContent")  # with the folded run config
    images = chromium.evaluate("[...document.images].map(i => i.complete && i.naturalWidth > 0)")
    screenshot = chromium.screenshot()

    # Assert: no console error, no script, every image decoded, the run's figures in the text
    assert chromium.errors == []
    assert chromium.evaluate("document.scripts.length") == 0
    assert chromium.evaluate("document.title") == "MTF-Grasp report: q08-mtf-avg-s0"
    assert len(images) == 4 + 3 and all(images)  # accuracy, robots, timeline, bytes; 3 worst cases
    assert "final grasp accuracy 62.5 % after 2 of 2 rounds" in text
    for robot in ("R1", "R2", "R3", "R4"):
        assert f"\n{robot}\t" in text
    assert "accuracy\t75.0 %\t50.0 %\t25.0 %\t12.5 %\t0.0 %" in text  # R1..R4 and the hostile id
    assert HOSTILE in text and HOSTILE in all_text  # shown as text, not run
    assert "re-evaluated on the run's held-out test split" in text and "#3 " in text
    assert screenshot.shape == (900, 1280, 3)
    assert screenshot.std() > 20 and len(np.unique(screenshot.reshape(-1, 3), axis=0)) > 50  # not blank
