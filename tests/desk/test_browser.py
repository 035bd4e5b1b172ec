"""The operator's page in a real browser (issue 31, "Show"): Debian's headless chromium, driven by
Playwright's Python package with the system browser (never a downloaded one), against a real
`insight desk serve` on loopback with a temporary SQLite file.

A simulated robot raises help requests through the robot SDK (`insight_client.desk.DeskClient`,
which PUTs them with the robot token) and waits with its `wait_for_answer`; the operator logs in
through the form, sees the requests appear without reloading, and resumes one with a note through
the keyboard. The robot's wait returns that answer; a task string holding HTML renders as literal
text; a second operator's earlier answer shows as a 409 naming them; logout ends the session.

The second test is the issue's loop end to end with a real robot: a real sidecar (`insight serve
--record DIR`), a robot scoring its episode's steps with `HelpClient` until the sidecar decides
help, raising it through `DeskClient`; the operator resumes it on the page, the robot's
`wait_for_answer` returns resume and it finishes its episode; `insight label import --desk`
turns the answer into a label, read back from the recording: the resumed step, help false, by
`desk:ada`.

The camera frames are JPEGs drawn by the same browser (a canvas), so the test needs no image
library. `INSIGHT_DESK_SCREENSHOT=docs/img/desk-page.png` writes the page's screenshot there
(the docs' figure); otherwise it goes to the test's temporary folder.
"""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from insight_client.decision import HelpDecision
from insight_client.desk import DeskAnswer, DeskClient, DeskRequest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
XSS_TASK = "<script>alert(1)</script><img src=x onerror=alert(2)>"
LIVE_S = 15.0          # generous: a request must show within a second; the machine may be loaded
MAX_SCREENSHOT_BYTES = 200_000
OPEN_POLL = re.compile(r"/api/v1/requests\?state=open")   # the page's poll of the open requests

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path(CHROMIUM).exists(),
                       reason=f"{CHROMIUM} is absent: install Debian's chromium (apt-get install chromium)"),
]
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the dev extra")


# ---- the desk ----------------------------------------------------------------------------------

@dataclass
class Desk:
    url: str
    db: str                        # its --db URL
    robot_token: str
    operators: dict[str, str]      # name -> token
    process: subprocess.Popen
    log: Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(desk: Desk, deadline_s: float = 60.0) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        if desk.process.poll() is not None:
            raise AssertionError(f"the desk exited with {desk.process.returncode}:\n{desk.log.read_text()}")
        try:
            with urllib.request.urlopen(f"{desk.url}/readyz", timeout=2) as resp:
                if resp.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.1)
    raise AssertionError(f"the desk was not ready within {deadline_s} s:\n{desk.log.read_text()}")


@pytest.fixture
def desk(tmp_path: Path) -> Iterator[Desk]:
    robot_token = secrets.token_hex(16)
    operators = {"ada": secrets.token_hex(16), "bob": secrets.token_hex(16)}
    (tmp_path / "robot.token").write_text(robot_token + "\n")
    (tmp_path / "operators.tokens").write_text("".join(f"{n}:{t}\n" for n, t in operators.items()))
    port, log, db = free_port(), tmp_path / "desk.log", f"sqlite:///{tmp_path / 'desk.sqlite3'}"
    command = [sys.executable, "-m", "insight_cli.main", "desk", "serve",
               "--host", "127.0.0.1", "--port", str(port), "--db", db,
               "--robot-token-file", str(tmp_path / "robot.token"),
               "--operator-token-file", str(tmp_path / "operators.tokens")]
    with log.open("wb") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
    d = Desk(f"http://127.0.0.1:{port}", db, robot_token, operators, process, log)
    try:
        wait_ready(d)
        yield d
    finally:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def call(desk: Desk, method: str, path: str, token: str, body: dict | None = None,
         timeout_s: float = 10.0) -> tuple[int, dict]:
    data = None if body is None else json.dumps(body).encode()
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
    req = urllib.request.Request(f"{desk.url}{path}", data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"{}")


# ---- the simulated robot -----------------------------------------------------------------------

def raise_help(robot: DeskClient, robot_id: str, task: str, step: int, frame: bytes | None,
               seed: int) -> DeskRequest:
    """A robot whose decision at `step` is help raises it with the episode's decisions so far."""
    probabilities = [min(0.97, 0.08 + 0.8 * (i / step) ** 3 + 0.04 * ((i * seed) % 5) / 5)
                     for i in range(step + 1)]
    decisions = [[i, round(p, 4), int(p >= 0.6)] for i, p in enumerate(probabilities)]
    decisions[step // 3][1:] = [None, 1]          # one fail-safe decision earlier in the episode
    decision = HelpDecision(help=True, scored=True, reason="model", source="sidecar", robot_id=robot_id,
                            episode_id=f"{robot_id}-ep-{seed:04d}", step_index=step,
                            probability=decisions[-1][1], model_version="insight-metaworld-v3")
    return robot.raise_help(decision, task=task, decisions=decisions, frame_jpeg=frame)


class AnswerWaiter(threading.Thread):
    """The robot's control loop, stopped on its request: `wait_for_answer` on a thread of its own."""

    def __init__(self, robot: DeskClient, request: DeskRequest, timeout_s: float = 120.0):
        super().__init__(daemon=True)
        self.robot, self.request, self.timeout_s = robot, request, timeout_s
        self.answer: DeskAnswer | None = None

    def run(self) -> None:
        self.answer = self.robot.wait_for_answer(self.request, self.timeout_s)


# ---- the browser -------------------------------------------------------------------------------

FRAME_SCRIPT = """([hue, step]) => {
  const c = document.createElement("canvas"); c.width = 320; c.height = 240;
  const g = c.getContext("2d");
  const sky = g.createLinearGradient(0, 0, 0, 240);
  sky.addColorStop(0, "#cfd6de"); sky.addColorStop(1, "#8d96a3");
  g.fillStyle = sky; g.fillRect(0, 0, 320, 240);
  g.fillStyle = "#6b4f3a"; g.fillRect(0, 150, 320, 90);                      // the table
  g.fillStyle = `hsl(${hue} 70% 45%)`; g.fillRect(185, 118, 42, 36);        // the object
  g.strokeStyle = "#2b2f36"; g.lineWidth = 9; g.lineCap = "round";          // the arm
  g.beginPath(); g.moveTo(20, 10); g.lineTo(120, 70); g.lineTo(175 + step % 20, 105); g.stroke();
  g.lineWidth = 4; g.beginPath(); g.moveTo(170 + step % 20, 100); g.lineTo(168 + step % 20, 122);
  g.moveTo(186 + step % 20, 104); g.lineTo(190 + step % 20, 124); g.stroke();
  g.fillStyle = "#fff"; g.font = "13px sans-serif"; g.fillText(`cam0  step ${step}`, 8, 232);
  return c.toDataURL("image/jpeg", 0.8).split(",")[1];
}"""


def draw_frame(page, hue: int, step: int) -> bytes:
    frame = base64.b64decode(page.evaluate(FRAME_SCRIPT, [hue, step]))
    assert frame[:3] == b"\xff\xd8\xff"
    return frame


def request_state(desk: Desk, request: DeskRequest) -> dict:
    status, reply = call(desk, "GET", f"/api/v1/requests/{request.request_id}", desk.operators["ada"])
    assert status == 200, (status, reply)
    return reply


def answer_of(desk: Desk, request: DeskRequest) -> DeskAnswer:
    """The answer as the desk holds it."""
    r = request_state(desk, request)
    return DeskAnswer(r["answer"], r["note"], r["answered_by"], r["answered_at"])


def card(page, request: DeskRequest):
    return page.locator(f'#open li[data-request-id="{request.request_id}"]')


def test_operator_answers_in_a_real_browser(desk: Desk, tmp_path: Path) -> None:
    with sync_api.sync_playwright() as pw, DeskClient(desk.url, token=desk.robot_token) as robot:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            run_operator_session(browser, desk, robot, tmp_path)
        finally:
            browser.close()
        assert robot.stats.rejected == 0 and robot.stats.dropped == 0, robot.stats


def run_operator_session(browser, desk: Desk, robot: DeskClient, tmp_path: Path) -> None:
    context = browser.new_context(viewport={"width": 1280, "height": 900}, device_scale_factor=1)
    page = context.new_page()
    dialogs, console_errors, navigations, script_errors = [], [], [], []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: script_errors.append(str(e)))

    frames = [draw_frame(page, hue, step) for hue, step in ((0, 57), (120, 31), (220, 88), (40, 12))]

    # Two robots ask before the operator arrives: one with a plain task, one whose task is HTML.
    mug_task = "pick up the red mug and put it on the top shelf"
    mug = raise_help(robot, "arm-03", mug_task, 57, frames[0], 3)
    xss = raise_help(robot, "arm-07", XSS_TASK, 31, frames[1], 7)
    waiter = AnswerWaiter(robot, mug)
    waiter.start()

    # Without a session the page sends the operator to the login form.
    page.goto(f"{desk.url}/")
    assert page.url.startswith(f"{desk.url}/login")
    page.get_by_label("Operator token").fill("not-a-token")
    page.get_by_role("button", name="Log in").click()
    sync_api.expect(page.get_by_role("alert")).not_to_be_empty()
    assert page.url.startswith(f"{desk.url}/login")
    page.get_by_label("Operator token").fill(desk.operators["ada"])
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(f"{desk.url}/")
    assert page.locator("#operator").text_content() == "ada"
    page.on("framenavigated", lambda f: navigations.append(f.url) if f == page.main_frame else None)
    page.evaluate("window.__notReloaded = true")

    # Both appear, oldest first, with frame, plot and the robot's strings as text.
    sync_api.expect(page.locator("#open li.request")).to_have_count(2, timeout=LIVE_S * 1000)
    ids = page.locator("#open li.request").evaluate_all("els => els.map(e => e.dataset.requestId)")
    assert ids == [mug.request_id, xss.request_id]
    assert card(page, mug).locator(".task").text_content() == mug_task
    assert card(page, mug).locator(".robot").text_content() == "arm-03"
    assert card(page, mug).locator(".step").text_content() == "57"
    assert card(page, mug).locator("svg polyline").count() == 1
    sync_api.expect(card(page, mug).locator(".frame img")).to_be_visible()
    assert card(page, mug).locator(".frame img").evaluate("img => img.complete && img.naturalWidth") == 320

    # The HTML in a task is literal text: no script ran, no element was injected.
    assert card(page, xss).locator(".task").text_content() == XSS_TASK
    assert page.locator("#open script").count() == 0
    assert page.locator('img[src="x"]').count() == 0
    assert card(page, xss).locator(".task *").count() == 0

    # While nothing changes the page's polls send the list's ETag and get 304s with no body; the
    # cards stay, and their ages count on.
    age = card(page, mug).locator(".age").text_content()
    with page.expect_response(lambda r: OPEN_POLL.search(r.url) is not None and r.status == 304,
                              timeout=LIVE_S * 1000) as unchanged:
        pass
    assert unchanged.value.request.headers.get("if-none-match", "").startswith('W/"')
    assert page.locator("#open li.request").count() == 2
    sync_api.expect(card(page, mug).locator(".age")).not_to_have_text(age, timeout=LIVE_S * 1000)

    # A request raised while the page is open appears without a reload.
    shelf = raise_help(robot, "arm-11", "open the drawer and take out the screwdriver", 88, frames[2], 11)
    sync_api.expect(card(page, shelf)).to_have_count(1, timeout=LIVE_S * 1000)

    # The oldest is selected; the operator writes a note (n) and resumes it (r) by keyboard.
    sync_api.expect(card(page, mug)).to_have_class("request selected", timeout=LIVE_S * 1000)
    page.keyboard.press("n")
    assert page.evaluate("document.activeElement.classList.contains('note')")
    page.keyboard.type("mug was only occluded by the gripper")
    page.keyboard.press("Escape")
    page.keyboard.press("r")
    waiter.join(timeout=60)
    assert waiter.answer is not None, "the robot's wait got no answer"
    assert (waiter.answer.answer, waiter.answer.answered_by) == ("resume", "ada")
    assert waiter.answer.note == "mug was only occluded by the gripper"
    sync_api.expect(card(page, mug)).to_have_count(0, timeout=LIVE_S * 1000)

    # It shows as answered by the operator, with the note.
    row = page.locator(f'#answered tr[data-request-id="{mug.request_id}"]')
    sync_api.expect(row).to_have_count(1, timeout=LIVE_S * 1000)
    cells = row.locator("td").all_text_contents()
    assert cells[1:4] == ["resume (false alarm)", "ada", "arm-03"]
    assert cells[-1] == "mug was only occluded by the gripper"

    # The session's answers need the CSRF token: the same POST without it is refused.
    status = page.evaluate("""id => fetch(`/api/v1/requests/${id}/answer`, {method: "POST",
        headers: {"Content-Type": "application/json"}, body: JSON.stringify({answer: "resume", note: ""})})
        .then(r => r.status)""", shelf.request_id)
    assert status in (400, 401, 403), status
    assert request_state(desk, shelf)["state"] == "open"

    # The docs' screenshot: three open requests with frames, one answered.
    blocks = raise_help(robot, "arm-02", "stack the blue block on the green one", 12, frames[3], 2)
    sync_api.expect(page.locator("#open li.request")).to_have_count(3, timeout=LIVE_S * 1000)
    page.wait_for_function("[...document.querySelectorAll('#open img:not([hidden])')]"
                           ".every(i => i.complete && i.naturalWidth > 0)", timeout=LIVE_S * 1000)
    save_screenshot(page, tmp_path)

    # A second operator answers first while this page's view is stale (its polls fail, and it says
    # so): its own answer then gets 409, and the page names who answered.
    blocked = []
    page.route(OPEN_POLL, lambda route: (blocked.append(route.request.url), route.abort()))
    sync_api.expect(page.locator("#live")).to_have_attribute("data-state", "down", timeout=LIVE_S * 1000)
    assert blocked                  # polls run one after another: none that started earlier is in flight
    status, _ = call(desk, "POST", f"/api/v1/requests/{shelf.request_id}/answer", desk.operators["bob"],
                     {"answer": "take_over", "note": ""})
    assert status == 200
    card(page, shelf).get_by_role("button", name="Take over").click()
    sync_api.expect(page.locator("#message")).to_contain_text("take over by bob", timeout=LIVE_S * 1000)
    sync_api.expect(card(page, shelf)).to_have_count(0)
    page.unroute(OPEN_POLL)
    sync_api.expect(page.locator("#live")).to_have_attribute("data-state", "ok", timeout=LIVE_S * 1000)
    answered = request_state(desk, shelf)
    assert (answered["answer"], answered["answered_by"]) == ("take_over", "bob")

    # The other answers by keyboard: j/k move the selection; abort takes a second press.
    for _ in range(3):
        page.keyboard.press("k")
    sync_api.expect(card(page, xss)).to_have_class("request selected")
    page.keyboard.press("j")
    sync_api.expect(card(page, blocks)).to_have_class("request selected")
    page.keyboard.press("a")
    sync_api.expect(page.locator("#message")).to_contain_text("again")
    assert request_state(desk, blocks)["state"] == "open"
    page.keyboard.press("a")
    assert robot.wait_for_answer(blocks, 60) == answer_of(desk, blocks)
    assert (blocks.answer.answer, blocks.answer.answered_by) == ("abort", "ada")
    sync_api.expect(card(page, blocks)).to_have_count(0, timeout=LIVE_S * 1000)
    page.keyboard.press("ArrowUp")
    sync_api.expect(card(page, xss)).to_have_class("request selected")
    page.keyboard.press("t")
    assert robot.wait_for_answer(xss, 60) == answer_of(desk, xss)
    assert (xss.answer.answer, xss.answer.note) == ("take_over", "")
    sync_api.expect(page.locator("#empty")).to_be_visible(timeout=LIVE_S * 1000)
    row = page.locator(f'#answered tr[data-request-id="{xss.request_id}"]')
    sync_api.expect(row).to_have_count(1, timeout=LIVE_S * 1000)
    assert row.locator("td").nth(5).text_content() == XSS_TASK

    # Nothing reloaded, nothing ran, the page's script never threw, the CSP was never violated.
    assert page.evaluate("window.__notReloaded === true")
    assert navigations == []
    assert dialogs == []
    assert script_errors == []
    assert [e for e in console_errors if "Content Security Policy" in e] == []

    # Logout ends the session: the page is the login form again and the API refuses the cookie.
    page.get_by_role("button", name="Log out").click()
    page.wait_for_url(f"{desk.url}/login*")
    assert page.evaluate("fetch('/api/v1/requests?state=open').then(r => r.status)") == 401
    page.goto(f"{desk.url}/")
    assert page.url.startswith(f"{desk.url}/login")
    context.close()


def save_screenshot(page, tmp_path: Path) -> None:
    target = Path(os.environ.get("INSIGHT_DESK_SCREENSHOT") or tmp_path / "desk-page.png")
    shot = tmp_path / "shot.png"
    page.screenshot(path=str(shot), full_page=True)
    png = shot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(png) < MAX_SCREENSHOT_BYTES, f"the screenshot is {len(png)} bytes"
    if target != shot:
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, target)


# ---- the loop with a real robot: sidecar -> desk -> page -> robot -> label ---------------------

ROBOT_ID, EPISODE_ID, ROBOT_TASK = "arm-21", "arm-21-ep-0001", "put the sponge in the sink"


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory):
    """A random-init strong model whose threshold makes about half of the steps ask for help, and
    the episode's feature steps (the client tests' checkpoint)."""
    from tests.server.conftest import make_steps, write_checkpoint

    steps = make_steps(12, seed=3)
    return write_checkpoint(tmp_path_factory.mktemp("browser-ckpt") / "strong", 0, steps=steps), steps


class SidecarRobot(threading.Thread):
    """A simulated robot on a real sidecar: it scores its episode step by step with HelpClient until
    the sidecar decides help, raises that decision through the desk SDK with the episode's decisions
    so far, and stays stopped in `wait_for_answer`; resumed, it finishes the episode (success)."""

    def __init__(self, address: str, desk: DeskClient, steps: list):
        super().__init__(daemon=True)
        self.address, self.desk, self.steps = address, desk, steps
        self.decisions: list[list] = []
        self.decision: HelpDecision | None = None
        self.request: DeskRequest | None = None
        self.answer: DeskAnswer | None = None
        self.raised = threading.Event()
        self.errors: list[BaseException] = []

    def run(self) -> None:
        from insight_client.grpc_client import HelpClient
        from insight_client.payload import features_request

        try:
            with HelpClient(self.address, deadline_s=30.0) as client:
                for i, x in enumerate(self.steps):
                    d = client.decide(features_request(x, ROBOT_ID, EPISODE_ID, i, task=ROBOT_TASK))
                    self.decisions.append([i, d.probability, int(d.help)])
                    if d.help:
                        self.decision = d
                        self.request = self.desk.raise_help(d, task=ROBOT_TASK, decisions=self.decisions)
                        self.raised.set()
                        self.answer = self.desk.wait_for_answer(self.request, 120)
                        break
                resumed = self.answer is not None and self.answer.answer == "resume"
                client.end_episode(ROBOT_ID, EPISODE_ID, "success" if resumed else "unknown")
        except BaseException as e:  # noqa: BLE001 (reported by the test)
            self.errors.append(e)
        finally:
            self.raised.set()


def login(page, desk: Desk, name: str) -> None:
    page.goto(f"{desk.url}/login")
    page.get_by_label("Operator token").fill(desk.operators[name])
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(f"{desk.url}/")
    assert page.locator("#operator").text_content() == name


def recorded(rec: Path, step: int) -> bool:
    from insight_core.recordings import read_recording

    if not rec.is_dir():
        return False
    steps = read_recording(rec).episode_steps().get((ROBOT_ID, EPISODE_ID))
    return steps is not None and step in steps.tolist()


def test_the_resumed_step_of_a_real_robot_lands_as_a_label(desk: Desk, model, tmp_path: Path,
                                                           capsys) -> None:
    from insight_cli.main import main
    from insight_client.grpc_client import HelpClient
    from insight_core.recordings import read_labels
    from insight_fleet.process import spawn_sidecar

    checkpoint, steps = model
    rec = tmp_path / "rec"
    with spawn_sidecar(checkpoint, "--workers", "1", "--runtime", "eager", "--keep-warm-s", "0",
                       "--record", str(rec)) as sidecar, \
            DeskClient(desk.url, token=desk.robot_token) as sdk, sync_api.sync_playwright() as pw:
        HelpClient(sidecar.grpc_address, deadline_s=5.0).wait_ready(60)
        robot = SidecarRobot(sidecar.grpc_address, sdk, steps)
        robot.start()
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            login(page, desk, "ada")
            assert robot.raised.wait(120) and not robot.errors, robot.errors
            decision, request = robot.decision, robot.request
            assert decision is not None and decision.scored and decision.source == "sidecar", decision
            step = decision.step_index
            assert robot.decisions[-1] == [step, decision.probability, 1]

            # The sidecar's decision is on the page as the robot raised it.
            sync_api.expect(card(page, request)).to_have_count(1, timeout=LIVE_S * 1000)
            assert card(page, request).locator(".robot").text_content() == ROBOT_ID
            assert card(page, request).locator(".task").text_content() == ROBOT_TASK
            assert card(page, request).locator(".step").text_content() == str(step)
            assert card(page, request).locator(".probability").text_content() == f"{decision.probability:.2f}"
            assert card(page, request).locator(".model").text_content() == decision.model_version
            assert robot.is_alive() and robot.answer is None  # stopped until a person answers

            # The operator resumes it; the robot's wait returns resume and it finishes its episode.
            card(page, request).get_by_role("button", name="Resume (false alarm)").click()
            robot.join(60)
            assert not robot.is_alive() and not robot.errors, robot.errors
            assert robot.answer is not None
            assert (robot.answer.answer, robot.answer.answered_by) == ("resume", "ada")
            sync_api.expect(card(page, request)).to_have_count(0, timeout=LIVE_S * 1000)
        finally:
            browser.close()

        # The answer becomes a label: the step is in the recording (the sidecar flushes each
        # second), then `insight label import --desk` reads the running desk's database.
        deadline = time.monotonic() + 60
        while not recorded(rec, step):
            assert time.monotonic() < deadline, f"step {step} of {EPISODE_ID} never reached {rec}"
            time.sleep(0.1)
        capsys.readouterr()
        assert main(["label", "import", "--desk", desk.db, "--recording", str(rec)]) == 0
        out = capsys.readouterr().out
        assert "1 answered desk requests: 1 new labels (1 resume, 0 take_over" in out, out
    labels, unreadable = read_labels(rec)
    assert unreadable == 0
    assert [(lab.robot_id, lab.episode_id, lab.first_step, lab.last_step, lab.help, lab.labeller, lab.outcome)
            for lab in labels] == [(ROBOT_ID, EPISODE_ID, step, step, False, "desk:ada", "")]
    assert sdk.stats.rejected == 0 and sdk.stats.answered == 1, sdk.stats


def test_the_page_says_how_many_are_open_past_its_page(desk: Desk) -> None:
    """The desk lists at most 200 open requests; with more open the count reads "200 of N" (the
    list reply's open_total), and the title counts them all."""
    total = 203
    for n in range(total):
        body = {"robot_id": f"arm-{n:03d}", "episode_id": "ep-1", "step": 3, "reason": "model",
                "decisions": [[3, 0.9, 1]]}
        status, reply = call(desk, "PUT", f"/api/v1/requests/{secrets.token_hex(16)}", desk.robot_token,
                             body)
        assert status == 201, reply
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.goto(f"{desk.url}/login")
            page.get_by_label("Operator token").fill(desk.operators["ada"])
            page.get_by_role("button", name="Log in").click()
            page.wait_for_url(f"{desk.url}/")
            sync_api.expect(page.locator("#open-count")).to_have_text(f"200 of {total}",
                                                                      timeout=LIVE_S * 1000)
            assert page.locator("#open li.request").count() == 200
            assert page.title().startswith(f"({total})")
        finally:
            browser.close()
