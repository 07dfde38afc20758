"""The web console and the phone page in a real headless Chromium (Debian's, driven by
Playwright), over HTTPS with the self-signed certificate the web process made, against
the whole default rig (`teledemo launch`, the `phone` input device)."""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from teledemo.common.episode_client import EpisodeClient
from teledemo.schemas import (
    ControlRequest,
    ControlSource,
    EpisodeStatus,
    PhoneSample,
    RobotState,
    RobotStatus,
    WebStatus,
    topics,
)

from .conftest import LAUNCH, camera_rate_overrides, free_port, loopback_router
from .harness import RigUnderTest, cli_argv, set_args, wait_until

pytestmark = pytest.mark.slow  # every test here starts processes

CHROMIUM = "/usr/lib/chromium/chromium"
PHONE = {"viewport": {"width": 390, "height": 844}, "has_touch": True, "is_mobile": True}
SCREENSHOTS = os.environ.get("TELEDEMO_SCREENSHOTS", "")
"""A folder to keep the pages' screenshots in (the README's come from here)."""


CAMERA_HZ = 15
"""The rig's camera rate: half the default, so that the cameras have CPU to spare on this
2-core machine under load, and a rate that falls is the web process's doing."""


class Rig(RigUnderTest):
    """The default rig with the phone as its input, its web process on a free port, its
    cameras at CAMERA_HZ."""

    def __init__(self, tmp: Path, zenoh_section: dict):
        self.data, self.tls = tmp / "data", tmp / "tls"
        self.port = free_port()
        self.prefix = f"teledemo/test/web_{self.port}"
        overrides = {
            "input.device": "phone",
            "rig.prefix": self.prefix,
            "zenoh": zenoh_section,
            "bridge.port": 0,
            "web.port": self.port,
            "web.tls_dir": self.tls,
            "web.qr": "false",
        }
        launch = cli_argv(
            "launch",
            str(LAUNCH),
            "--data",
            str(self.data),
            *set_args(overrides),
            *camera_rate_overrides(CAMERA_HZ),
        )
        # Under deathsig: a test run killed mid-way leaves no rig running.
        argv = [sys.executable, "-m", "teledemo.common.deathsig", *launch]
        watch = [topics.ROBOT_STATE, topics.ROBOT_STATUS, topics.EPISODE_STATUS, topics.WEB_STATUS]
        queued = [
            topics.ROBOT_STATE,
            topics.PHONE_SAMPLE,
            topics.EPISODE_STATUS,
            topics.ROBOT_ESTOP,
            topics.ROBOT_STATUS,
        ]
        env = {**os.environ, "TELEDEMO_SUPERVISOR_PID": str(os.getpid())}
        super().__init__(
            [argv],
            tmp / "launch.log",
            self.prefix,
            zenoh_section,
            watch,
            queued,
            name="web-test",
            env=env,
        )
        self.states: list[RobotState] = []
        self.samples: list[PhoneSample] = []
        self.statuses: list[EpisodeStatus] = []
        self.estop_messages = 0
        self.wait(lambda: self.robot_state() is not None, 90, "the robot's state")
        self.wait(lambda: self.get("/")[0] == 401, 60, "the web process answering")
        self.token = (self.tls / "token").read_text().strip()
        self.wait(lambda: isinstance(self.sm[topics.EPISODE_STATUS], EpisodeStatus), 30, "logger")

    def url(self, path: str = "/", token: str | None = None) -> str:
        token = self.token if token is None else token
        return f"https://127.0.0.1:{self.port}{path}" + (f"?token={token}" if token else "")

    def get(self, path: str, headers: dict | None = None) -> tuple[int, str]:
        cert = self.tls / "cert.pem"  # the made certificate
        if not cert.exists():
            return 0, ""  # not made yet: not answering either
        ctx = ssl.create_default_context(cafile=cert)
        req = urllib.request.Request(f"https://127.0.0.1:{self.port}{path}", headers=headers or {})
        try:
            with urllib.request.urlopen(req, context=ctx, timeout=5) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()
        except (urllib.error.URLError, ConnectionError):
            return 0, ""

    def pump(self) -> None:
        self.sm.update(timeout=0.01)
        for topic, _recv, msg in self.sm.drain():
            if isinstance(msg, RobotState) and topic == topics.ROBOT_STATE:
                self.states.append(msg)
            elif isinstance(msg, PhoneSample):
                self.samples.append(msg)
            elif isinstance(msg, EpisodeStatus):
                self.statuses.append(msg)
            elif topic == topics.ROBOT_ESTOP:
                self.estop_messages += 1

    def wait(self, ok, timeout: float, what: str, page=None) -> None:
        """Until ok(), taking in messages (and letting the browser's events run)."""

        def between() -> None:
            self.pump()
            if page is not None:
                page.wait_for_timeout(20)

        wait_until(what, ok, timeout, self.procs, between=between, describe=self.tail)

    def robot_state(self) -> RobotState | None:
        msg = self.sm[topics.ROBOT_STATE]
        return msg if isinstance(msg, RobotState) else None

    def estop(self) -> bool | None:
        msg = self.sm[topics.ROBOT_STATUS]
        return msg.estop if isinstance(msg, RobotStatus) else None


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with loopback_router() as section:
        rig = Rig(tmp_path_factory.mktemp("web"), section)
        yield rig
        rig.close()


@pytest.fixture(scope="module")
def playwright():
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium (make system-deps does)")
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(playwright):
    b = playwright.chromium.launch(executable_path=CHROMIUM)
    yield b
    b.close()


@pytest.fixture
def home(rig):
    """A new scene, the arm at its start pose: no test inherits a pose at a joint limit."""
    reply = EpisodeClient(rig.bus).reset(timeout_s=10)
    assert reply.ok, reply.message
    rig.wait(lambda: rig.estop() is False, 5, "no e-stop")
    yield
    rig.pump()


def new_page(browser, rig: Rig, path: str, **context):
    # bypass_csp: the pages forbid eval, which Playwright's wait_for_function uses.
    ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True, **context)
    page = ctx.new_page()
    page.goto(rig.url(path))
    page.wait_for_function("window.teledemo && teledemo.connected", timeout=60000)
    return page


def screenshot(page, name: str) -> None:
    if SCREENSHOTS:
        Path(SCREENSHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SCREENSHOTS) / name))


def phone_page(browser, rig: Rig):
    """The phone page, its motion sensors allowed from a tap (Chromium asks, as iOS does)."""
    page = new_page(browser, rig, "/phone", **PHONE)
    page.click("#sensors")
    page.wait_for_function("document.getElementById('sensors').textContent === 'motion sensors on'")
    return page


def orient(page, alpha: float, beta: float = 0.0, gamma: float = 0.0) -> None:
    page.evaluate(
        "([a, b, g]) => window.dispatchEvent(new DeviceOrientationEvent('deviceorientation',"
        " {alpha: a, beta: b, gamma: g}))",
        [alpha, beta, gamma],
    )


def hold(page) -> None:
    box = page.locator("#hold").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()


def centre(page, selector: str, dx: float = 0.0, dy: float = 0.0) -> dict:
    """A touch point at an element's centre, moved by (dx, dy) of its half size."""
    box = page.locator(selector).bounding_box()
    return {
        "x": box["x"] + box["width"] * (1 + dx) / 2,
        "y": box["y"] + box["height"] * (1 + dy) / 2,
    }


def drive_with_two_thumbs(rig: Rig, page, until, stick_up: float, timeout: float = 20) -> None:
    """One thumb holds the button, the other pushes the stick up (forward), as on a
    phone: real touch events (CDP), two at once; until `until()` holds."""
    cdp = page.context.new_cdp_session(page)
    held = {**centre(page, "#hold"), "id": 1}
    stick = {**centre(page, "#stick"), "id": 2}
    pushed = {**centre(page, "#stick", dy=-stick_up), "id": 2}
    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [held]})
    cdp.send("Input.dispatchTouchEvent", {"type": "touchStart", "touchPoints": [held, stick]})
    cdp.send("Input.dispatchTouchEvent", {"type": "touchMove", "touchPoints": [held, pushed]})
    try:
        rig.wait(until, timeout, "the arm to move with the stick", page)
    finally:
        cdp.send("Input.dispatchTouchEvent", {"type": "touchEnd", "touchPoints": []})
        cdp.detach()


def moved_since(states: list[RobotState], stamp_ns: int) -> float:
    """How far the arm moved from its first state at or after stamp_ns (radians, the
    joint that moved most)."""
    later = [s.joint_pos for s in states if s.stamp_ns >= stamp_ns]
    return float(np.max(np.abs(np.array(later) - later[0]))) if len(later) > 1 else 0.0


def still_since(states: list[RobotState], stamp_ns: int, eps: float = 2e-3) -> int | None:
    """The stamp of the first state after `stamp_ns` from which the arm never moved more
    than eps between two states, or None if it still moves."""
    later = [s for s in states if s.stamp_ns >= stamp_ns]
    for i in range(1, len(later)):
        steps = [
            np.max(np.abs(b.joint_pos - a.joint_pos)) for a, b in itertools.pairwise(later[i - 1 :])
        ]
        if all(step <= eps for step in steps):
            return later[i - 1].stamp_ns
    return None


def turn(rig: Rig, page, until=None, seconds: float = 0.0, step_deg: float = 2.0) -> None:
    """Turn the phone about the vertical, a step every 20 ms (up to 45 degrees): until
    `until()` holds (failing after 20 s), or for `seconds` where nothing should happen."""
    deadline = time.monotonic() + (seconds or 20.0)
    alpha = 0.0
    while not (until and until()):
        if time.monotonic() >= deadline:
            assert until is None, f"waited 20 s for the arm to turn with the phone: {rig.tail()}"
            return
        alpha += step_deg
        orient(page, max(-45.0, min(alpha, 45.0)))
        page.wait_for_timeout(20)
        rig.pump()


def turned(rig: Rig, since_ns: int, rad: float = 0.05):
    return lambda: moved_since(rig.states, since_ns) > rad


# -- security ---------------------------------------------------------------------------


def test_a_missing_or_wrong_token_is_refused_and_nothing_reaches_the_bus(rig, browser):
    rig.pump()
    samples, estops = len(rig.samples), rig.estop_messages
    assert rig.get("/")[0] == 401
    assert rig.get("/?token=wrong")[0] == 401
    assert rig.get("/static/console.js")[0] == 401
    assert rig.get("/ws?page=phone", {"Authorization": "Bearer nope"})[0] == 401
    status, body = rig.get("/", {"Authorization": f"Bearer {rig.token}"})
    assert status == 200 and "teledemo console" in body
    # A real page with a wrong token: refused, and its socket never opens.
    ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True, **PHONE)
    page = ctx.new_page()
    response = page.goto(rig.url("/phone", token="not-the-token"))
    assert response.status == 401 and "needs the rig's token" in page.content()
    opened = page.evaluate(
        """() => new Promise((done) => {
            const ws = new WebSocket(`wss://${location.host}/ws?page=phone`);
            ws.onopen = () => { ws.send(JSON.stringify({type: 'estop', engaged: true}));
                                done('open'); };
            ws.onerror = () => done('refused');
        })"""
    )
    assert opened == "refused"
    ctx.close()
    # The refusals were counted, and nothing was published meanwhile.
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        rig.pump()
    assert (len(rig.samples), rig.estop_messages) == (samples, estops)
    assert rig.estop() is False


def test_malformed_and_nan_messages_are_dropped_and_counted(rig, browser):
    page = phone_page(browser, rig)
    page.evaluate("teledemo.pause = true")
    rig.sm.update(timeout=0.1)
    rig.wait(lambda: isinstance(rig.sm[topics.WEB_STATUS], WebStatus), 5, "web/status", page)
    invalid = rig.sm[topics.WEB_STATUS].invalid
    rig.pump()
    samples = len(rig.samples)
    page.evaluate(
        """() => { const ws = teledemo.socket;
            ws.send('not json');
            ws.send(JSON.stringify({type: 'phone', seq: 7, t: 'soon'}));
            ws.send(JSON.stringify({type: 'phone', seq: 8, t: pageNow(), stick: [NaN, 0]}));
            ws.send(JSON.stringify({type: 'phone', seq: 9, t: pageNow(), held: true,
                                    orientation: [1, 2]}));
            ws.send(JSON.stringify({type: 'launch', what: 'rockets'})); }"""
    )
    rig.wait(lambda: rig.sm[topics.WEB_STATUS].invalid >= invalid + 5, 5, "5 counted", page)
    page.wait_for_timeout(300)
    rig.pump()
    assert len(rig.samples) == samples  # none of them reached the bus
    page.context.close()


def test_a_socket_from_another_origin_is_refused(rig):
    status, body = rig.get(
        f"/ws?page=phone&token={rig.token}",
        {
            "Origin": "https://evil.example",
            "Connection": "Upgrade",
            "Upgrade": "websocket",
            "Sec-WebSocket-Version": "13",
            "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
        },
    )
    assert status == 403 and "origin https://evil.example refused" in body


# -- the phone --------------------------------------------------------------------------


def test_a_new_page_is_pinged_over_its_first_second_not_in_one_burst(rig, browser):
    """A page still loading answers late: pings sent at once would all wait behind its
    scripts and leave the clock offset off by half that wait."""
    ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True, **PHONE)
    page = ctx.new_page()
    pings: list[float] = []

    def on_socket(ws) -> None:
        ws.on(
            "framereceived",
            lambda payload: (
                pings.append(time.monotonic()) if '"type": "ping"' in str(payload) else None
            ),
        )

    page.on("websocket", on_socket)
    page.goto(rig.url("/phone"))
    deadline = time.monotonic() + 30
    while len(pings) < 10 and time.monotonic() < deadline:
        page.wait_for_timeout(100)
    assert len(pings) >= 10, pings
    # Spaced 0.1 s by the server: a burst comes in one go, and the regular 2 s pings
    # would take 18 s. (Playwright may hand over frames that came close together at once,
    # so single gaps say little.)
    assert 0.5 < pings[9] - pings[0] < 5.0, pings
    ctx.close()


def test_the_phone_moves_the_arm_while_held_and_release_stops_it_within_200_ms(rig, browser, home):
    page = phone_page(browser, rig)
    orient(page, 0.0)
    rig.wait(
        lambda: rig.samples and rig.samples[-1].orientation == [0.0, 0.0, 0.0],
        5,
        "the page's orientation on phone/sample",
        page,
    )
    start = time.time_ns()
    turn(rig, page, seconds=0.5)  # not held: the turns move nothing
    assert moved_since(rig.states, start) < 1e-3
    hold(page)
    turn(rig, page, turned(rig, time.time_ns()))
    assert rig.samples[-1].held and rig.samples[-1].clock_rtt_ns > 0  # its clock is measured
    released = time.time_ns()
    page.mouse.up()
    rig.wait(
        lambda: (
            still_since(rig.states, released) is not None
            and rig.states[-1].stamp_ns > released + 0.5e9
        ),
        5,
        "the arm to stop",
        page,
    )
    stopped = still_since(rig.states, released)
    assert (stopped - released) / 1e6 < 200, f"stopped {(stopped - released) / 1e6:.0f} ms after"
    screenshot(page, "web_phone.png")
    page.context.close()


EPISODE_BUTTONS = ("#start", "#stop", "#success", "#failure", "#discard")


@pytest.mark.slow
def test_the_phones_episode_buttons_fit_on_its_first_screen(rig, browser):
    """At 390x844 (an iPhone 12 to 15) Success, Failure and Discard were below the fold:
    the operator, a thumb on HOLD TO MOVE, had to scroll for them. Every control fits on
    the first screen, the stick and the hold button still a thumb's size."""
    page = phone_page(browser, rig)
    screenshot(page, "phone_first_screen.png")
    height = PHONE["viewport"]["height"]
    for selector in EPISODE_BUTTONS:
        box = page.locator(selector).bounding_box()
        assert box is not None and box["height"] >= 44, (selector, box)  # a tap target
        assert box["y"] >= 0 and box["y"] + box["height"] <= height, (selector, box)
    assert page.evaluate("document.scrollingElement.scrollHeight") <= height  # no scroll
    hold_box = page.locator("#hold").bounding_box()
    stick = page.locator("#stick").bounding_box()
    assert hold_box["height"] >= 80 and stick["width"] >= 150, (hold_box, stick)
    page.context.close()


def test_when_the_phone_stops_sending_the_arm_holds(rig, browser, home):
    page = phone_page(browser, rig)
    orient(page, 0.0)
    hold(page)
    turn(rig, page, turned(rig, time.time_ns()))
    page.evaluate("teledemo.pause = true")  # as a lost network would: nothing more comes
    rig.pump()
    silent = rig.samples[-1].stamp_ns
    rig.wait(
        lambda: (
            still_since(rig.states, silent) is not None and rig.states[-1].stamp_ns > silent + 0.7e9
        ),
        5,
        "the arm to hold",
        page,
    )
    held_after = (still_since(rig.states, silent) - silent) / 1e6
    # The input holds after 200 ms of silence; the command then in force expires at once.
    assert held_after < 400, f"held {held_after:.0f} ms after the last message"
    page.mouse.up()
    page.context.close()


IWER = "iwer@2.5.0"
"""The WebXR emulator (npm, Meta's Immersive Web Emulation Runtime): headless Chromium has
no immersive sessions of its own. Installed for the tests only, never served by the rig."""


@pytest.fixture(scope="module")
def iwer_script() -> str:
    cache = Path(__file__).resolve().parent.parent / ".test-cache" / "npm"
    build = cache / "node_modules" / "iwer" / "build" / "iwer.min.js"
    if not build.exists():
        if not shutil.which("npm"):
            pytest.fail("npm is needed to install the WebXR emulator (apt-get install npm)")
        run = subprocess.run(
            ["npm", "install", "--prefix", str(cache), IWER, "--no-audit", "--no-fund"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert run.returncode == 0, run.stderr[-2000:]
    return build.read_text()


def test_a_webxr_phone_drives_the_hand_by_its_6dof_pose(rig, browser, home, iwer_script):
    ctx = browser.new_context(ignore_https_errors=True, bypass_csp=True, **PHONE)
    # The emulator draws the session in a full-page layer; on a phone, dom-overlay keeps the
    # page's buttons on top of the camera view: here the layer lets taps through.
    ctx.add_init_script(
        iwer_script
        + """
        const layer = document.createElement("div");
        layer.style.pointerEvents = "none";
        window.xrDevice = new IWER.XRDevice(IWER.metaQuest3, {canvasContainer: layer});
        window.xrDevice.installRuntime({forceInstall: true});  // over headless's inline-only
        """
    )
    page = ctx.new_page()
    page.goto(rig.url("/phone"))
    page.wait_for_function("window.teledemo && teledemo.connected")
    page.locator("#xr").click()  # shown only where immersive-ar is supported
    rig.wait(
        lambda: rig.samples and len(rig.samples[-1].xr_pose) == 7,
        10,
        "a WebXR pose on phone/sample",
        page,
    )
    start_x = rig.robot_state().ee_pos[0]
    hold(page)
    deadline = time.monotonic() + 20
    z = 0.0
    while rig.robot_state().ee_pos[0] - start_x < 0.05:  # 5 cm forward
        assert time.monotonic() < deadline, "the hand did not follow the phone's pose"
        z = max(z - 0.002, -0.06)  # the phone moves away from the user: forward
        page.evaluate(f"xrDevice.position.z = {z}")
        page.wait_for_timeout(20)
        rig.pump()
    page.mouse.up()
    assert all(len(s.xr_pose) == 7 for s in rig.samples[-10:])  # driven by the pose
    ctx.close()


# -- the console ------------------------------------------------------------------------


def canvas_pixels(page, camera: str) -> np.ndarray:
    """The camera view as the page shows it, 80x60 grey levels read back from its canvas."""
    values = page.evaluate(
        """(id) => { const c = document.getElementById(id);
            const small = document.createElement('canvas'); small.width = 80; small.height = 60;
            const g = small.getContext('2d'); g.drawImage(c, 0, 0, 80, 60);
            const d = g.getImageData(0, 0, 80, 60).data; const out = [];
            for (let i = 0; i < d.length; i += 4) out.push((d[i] + d[i + 1] + d[i + 2]) / 3);
            return out; }""",
        f"camera-{camera}",
    )
    return np.array(values)


def test_the_console_shows_live_frames_that_follow_the_arm(rig, browser, home):
    console = new_page(browser, rig, "/", viewport={"width": 1280, "height": 900})
    console.wait_for_function("teledemo.frames.filter(f => f[0] === 'front').length > 10")
    still_a = canvas_pixels(console, "front")
    console.wait_for_timeout(300)
    still_b = canvas_pixels(console, "front")
    assert np.abs(still_a - still_b).mean() < 0.5  # the arm is still, the picture too
    phone = phone_page(browser, rig)
    drive_with_two_thumbs(rig, phone, turned(rig, time.time_ns(), 0.2), stick_up=0.6)
    moved_at = rig.states[-1].stamp_ns
    # A frame of the arm where it is now (a loaded machine's cameras render behind).
    console.wait_for_function(
        f"teledemo.frames.some(f => f[0] === 'front' && f[2] >= {moved_at})", timeout=60000
    )
    moved = canvas_pixels(console, "front")  # the front camera sees the arm reach forward
    assert np.abs(moved - still_b).mean() > 1.0, "the console's picture did not follow the arm"
    frames = console.evaluate("teledemo.frames")
    assert {f[0] for f in frames} == {"front", "wrist"}
    screenshot(console, "web_console.png")
    phone.context.close()
    console.context.close()


def episode_metadata(path: Path) -> dict:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}["episode"]


def test_the_console_records_an_episode_with_the_typed_task_and_label(rig, browser):
    page = new_page(browser, rig, "/", viewport={"width": 1280, "height": 900})
    page.fill("#task", "stack the blue cube on the red one")
    page.click("#start")
    page.wait_for_function("document.getElementById('state').textContent.startsWith('RECORDING')")
    page.wait_for_timeout(1500)
    page.click("#success")
    page.wait_for_function("teledemo.replies.some(r => r.action === 'label' && r.ok)")
    page.keyboard.press("ArrowRight")  # the keyboard device's key for stop
    rig.wait(lambda: any(s.state == "saved" for s in rig.statuses), 30, "the episode saved", page)
    saved = next(s for s in rig.statuses if s.state == "saved")
    meta = episode_metadata(Path(saved.path))
    assert meta["task"] == "stack the blue cube on the red one"
    assert (meta["success"], meta["success_source"]) == ("true", "operator")
    page.wait_for_function("document.getElementById('saved').textContent !== '0'")
    assert page.text_content("#ratio").startswith("1/1")
    page.context.close()


def test_the_consoles_estop_freezes_the_arm(rig, browser, home):
    console = new_page(browser, rig, "/", viewport={"width": 1280, "height": 900})
    phone = phone_page(browser, rig)
    orient(phone, 0.0)
    hold(phone)
    turn(rig, phone, turned(rig, time.time_ns()))
    console.click("#estop")
    rig.wait(lambda: rig.estop() is True, 5, "the driver's e-stop", phone)
    console.wait_for_function("document.getElementById('estop').classList.contains('engaged')")
    engaged = rig.states[-1].stamp_ns
    turn(rig, phone, seconds=1.5, step_deg=-2.0)  # the operator keeps turning, back
    frozen = still_since(rig.states, engaged + 300_000_000)
    assert frozen is not None and rig.states[-1].stamp_ns > frozen + 1e9, "the arm kept moving"
    console.click("#estop")  # released: the next tests drive again
    rig.wait(lambda: rig.estop() is False, 5, "the e-stop cleared", phone)
    phone.mouse.up()
    phone.context.close()
    console.context.close()


def test_the_console_shows_who_is_in_control_and_its_buttons_ask_the_mapper(rig, browser):
    """The banner is the mapper's control/source (published here as the mapper would, in a
    rig with a policy); its buttons and the keyboard's keys ask on control/request."""
    from teledemo.common.bus import SubMaster

    requests = SubMaster(rig.bus, [], queued=[topics.CONTROL_REQUEST])
    page = new_page(browser, rig, "/", viewport={"width": 1280, "height": 900})
    assert page.is_hidden("#control")  # no policy seen: no banner
    source = ControlSource(source="policy", reason="start")

    def shown(text: str) -> None:
        rig.pm.send(topics.CONTROL_SOURCE, source)
        page.wait_for_function(
            f"document.getElementById('control-source').textContent === {text!r}", timeout=5000
        )

    shown("POLICY in control")
    assert page.get_attribute("#control", "class") == "policy"

    def asked() -> list[str]:
        requests.update(timeout=0.05)
        return [m.action for _, _, m in requests.drain() if isinstance(m, ControlRequest)]

    page.click("#control-takeover")
    assert wait_until("a takeover request", asked, 5) == ["takeover"]
    source = ControlSource(
        source="human", device="keyboard", reason="keyboard moved", interventions=1
    )
    shown("HUMAN in control (keyboard)")
    assert "1 takeover(s)" in page.text_content("#control-detail")
    page.keyboard.press("h")  # the keyboard device's handback key
    assert wait_until("a handback request", asked, 5) == ["handback"]
    source = ControlSource(source="paused", reason="web page: pause")
    shown("PAUSED")
    assert page.text_content("#control-pause-label") == "Resume"
    page.click("#control-pause")
    assert wait_until("a resume request", asked, 5) == ["pause_toggle"]
    requests.close()
    page.context.close()


def record(rig: Rig, seconds: float, page, task: str) -> dict:
    """One episode of `seconds`, started and stopped by request; its sync report."""
    rig.statuses.clear()
    client = EpisodeClient(rig.bus)
    assert client.request("start", task=task, timeout_s=5).ok
    started = time.monotonic()
    rig.wait(lambda: time.monotonic() - started > seconds, seconds + 5, "recording", page)
    assert client.request("stop", timeout_s=5).ok
    rig.wait(lambda: any(s.state == "saved" for s in rig.statuses), 30, "saved", page)
    saved = next(s for s in rig.statuses if s.state == "saved")
    return json.loads(episode_metadata(Path(saved.path))["sync"])


@pytest.fixture
def far_browser(playwright, tmp_path):
    """A Chromium at the lowest CPU priority: a page on another device, whose CPU (on
    this 2-core machine) must not be what slows the rig's cameras."""
    wrapper = tmp_path / "chromium-niced"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n 19 {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    b = playwright.chromium.launch(executable_path=str(wrapper))
    yield b
    b.close()


def test_a_slow_page_does_not_lower_the_recorded_frame_rate(rig, browser, far_browser):
    """A console whose CPU is throttled 20 times and a socket that never reads get few
    frames, and the episodes recorded meanwhile keep every frame at the rate the rig
    records without them (episodes with and without, in turn, on the same machine)."""
    idle = new_page(browser, rig, "/phone", **PHONE)  # drives the waits, shows no camera
    rates: dict[str, list[float]] = {"without": [], "with": []}
    shown, skipped = [], []
    for _round in range(2):
        idle.wait_for_timeout(1000)  # the last phase's pages and clients closed and gone
        sync = record(rig, 3.0, idle, "no slow pages")
        rates["without"] += [sync[c]["rate_hz"] for c in ("camera/front", "camera/wrist")]
        slow = new_page(far_browser, rig, "/", viewport={"width": 1280, "height": 900})
        slow.context.new_cdp_session(slow).send("Emulation.setCPUThrottlingRate", {"rate": 20})
        stuck = subprocess.Popen(
            [
                sys.executable,
                "-c",
                STUCK_CLIENT,
                str(rig.port),
                rig.token,
                str(rig.tls / "cert.pem"),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert stuck.stdout.readline().strip() == "open"
            # Opening a page costs the machine a burst of CPU: record once it drew frames.
            slow.wait_for_function("teledemo.frames.length >= 2", timeout=60000)
            idle.wait_for_timeout(1000)
            before = slow.evaluate("teledemo.frames.length")
            sync = record(rig, 3.0, idle, "slow pages")
            shown.append(slow.evaluate("teledemo.frames.length") - before)
            # Paced, it is sent only the newest frame once it drew the last: it skips the
            # frames that came meanwhile. Sent every frame, it would draw each in turn.
            seqs = [f[1] for f in slow.evaluate("teledemo.frames") if f[0] == "front"]
            skipped.append(float(np.mean(np.diff(seqs[-10:]))) if len(seqs) > 2 else math.inf)
        finally:
            stuck.kill()
            stuck.wait()
            slow.context.close()
        for camera in ("camera/front", "camera/wrist"):
            assert sync[camera]["dropped"] == 0, sync[camera]
            rates["with"].append(sync[camera]["rate_hz"])
    without, with_slow = (float(np.median(rates[k])) for k in ("without", "with"))
    # Held back by a client, the cameras would stall; the CPU a page costs this 2-core
    # machine moved one round's rate by up to a sixth (12.5 against 15 Hz, in CI).
    assert with_slow >= 0.8 * without, rates
    # Two cameras for 3 s each time: the throttled page drew far fewer.
    assert max(shown) < 0.5 * 2 * CAMERA_HZ * 3, shown
    assert min(skipped) > 3, f"the slow page drew frames 1 in {skipped} apart: not the newest"
    idle.context.close()


STUCK_CLIENT = """
import socket, ssl, sys, time
port, token, cafile = int(sys.argv[1]), sys.argv[2], sys.argv[3]
ctx = ssl.create_default_context(cafile=cafile)
s = ctx.wrap_socket(socket.create_connection(("127.0.0.1", port)), server_hostname="127.0.0.1")
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
s.sendall((f"GET /ws?page=console&token={token} HTTP/1.1\\r\\nHost: 127.0.0.1:{port}\\r\\n"
           "Upgrade: websocket\\r\\nConnection: Upgrade\\r\\nSec-WebSocket-Version: 13\\r\\n"
           "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\\r\\n\\r\\n").encode())
assert b" 101 " in s.recv(1024)
print("open", flush=True)
time.sleep(600)  # never reads again, never acknowledges a frame
"""
