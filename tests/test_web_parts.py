"""The web process's parts that need no server: certificate, token, rate limit, page
clock, phone messages; and the phone device's mapping (PhoneTeleop)."""

from __future__ import annotations

import datetime
import math
import os
import stat
from pathlib import Path

import pytest
from cryptography import x509

from teledemo.common.config import ConfigError, load_launch
from teledemo.processes.input_devices.phone import PhoneConfig, PhoneTeleop
from teledemo.processes.web_server.phone import PageClock, RateLimit, phone_sample
from teledemo.processes.web_server.server import console_keys
from teledemo.processes.web_server.tls import ensure_certificate, load_token, user_certificate
from teledemo.schemas import PhoneSample

NAMES = ["localhost", "127.0.0.1"]
LAUNCH = Path(__file__).parent.parent / "launch.yaml"


def test_console_keys_are_the_keyboards_and_do_what_the_mapper_does():
    keys = console_keys(load_launch(LAUNCH))
    assert keys["episode_toggle"] == {"key": "enter", "action": "toggle"}
    assert keys["episode_end"] == {"key": "right", "action": "stop"}
    assert keys["episode_rerecord"]["action"] == "rerecord"
    assert "quit" not in keys and "enable" not in keys  # the session's and the motion's
    rebound = console_keys(
        load_launch(
            LAUNCH,
            [
                "input.keyboard.buttons.label_success=s",
                'mapper.events={"keyboard": {"label_success": "stop_success", "quit": "stop"}}',
            ],
        )
    )
    assert rebound == {"label_success": {"key": "s", "action": "stop_success"}}


def serial(path) -> int:
    return x509.load_pem_x509_certificate(path.read_bytes()).serial_number


def test_a_certificate_is_made_once_kept_and_renewed_before_it_lapses(tmp_path):
    cert, note = ensure_certificate(tmp_path, NAMES, days=90, renew_days=14)
    assert "made a self-signed certificate" in note and "none was there" in note
    assert stat.S_IMODE(os.stat(cert.key).st_mode) == 0o600
    first = serial(cert.cert)
    kept, note = ensure_certificate(tmp_path, NAMES, days=90, renew_days=14)
    assert serial(kept.cert) == first and note.startswith("certificate ")
    # Ten days before it lapses: within renew_days, so made again.
    soon = cert.expires - datetime.timedelta(days=10)
    renewed, note = ensure_certificate(tmp_path, NAMES, days=90, renew_days=14, now=soon)
    assert serial(renewed.cert) != first and "lapses on" in note
    assert renewed.expires > cert.expires
    # A new address to listen on: the certificate must name it.
    moved, note = ensure_certificate(tmp_path, [*NAMES, "10.1.2.3"], days=90, renew_days=14)
    assert "does not name 10.1.2.3" in note
    san = x509.load_pem_x509_certificate(moved.cert.read_bytes()).extensions
    ips = san.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "10.1.2.3" in {str(ip) for ip in ips.get_values_for_type(x509.IPAddress)}
    (tmp_path / "cert.pem").write_text("not a certificate")
    _, note = ensure_certificate(tmp_path, NAMES, days=90, renew_days=14)
    assert "cannot be read" in note


def test_the_users_own_certificate_is_checked_and_errors_name_the_key(tmp_path):
    made, _ = ensure_certificate(tmp_path, NAMES, days=30, renew_days=1)
    cert = user_certificate(str(made.cert), str(made.key), "rig.yaml: web")
    assert cert.made is False and cert.expires == made.expires
    with pytest.raises(ConfigError, match=r"rig.yaml: web.key: .* needs its key"):
        user_certificate(str(made.cert), "", "rig.yaml: web")
    with pytest.raises(ConfigError, match=r"web.cert: .*nope.pem is not a file"):
        user_certificate(str(tmp_path / "nope.pem"), str(made.key), "rig.yaml: web")
    with pytest.raises(ConfigError, match=r"web.cert/key"):
        user_certificate(str(made.key), str(made.key), "rig.yaml: web")  # a key is no cert


def test_the_token_is_made_once_kept_private_and_a_configured_one_wins(tmp_path):
    path = tmp_path / "tls" / "token"
    token = load_token("", path)
    assert len(token) >= 20 and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert load_token("", path) == token
    assert load_token("mine", path) == "mine"


def test_the_rate_limit_lets_a_burst_through_then_the_rate():
    limit = RateLimit(rate_hz=10, burst=5)
    t = limit.t
    assert [limit.allow(t) for _ in range(7)] == [True] * 5 + [False] * 2
    assert limit.allow(t + 0.101) and not limit.allow(t + 0.101)  # one more per 1/10 s


def test_the_page_clock_takes_the_fastest_exchange():
    clock = PageClock()
    # The page's clock is 5 ms ahead. A slow exchange (40 ms, its answer late) and a
    # fast one (2 ms): the fast one tells the offset, within 1 ms.
    base = 1_000_000_000_000
    slow = clock.ping(now_ns=base)["id"]
    clock.pong(slow, page_ns=base + 35_000_000 + 5_000_000, now_ns=base + 40_000_000)
    fast = clock.ping(now_ns=base + 100_000_000)["id"]
    clock.pong(fast, page_ns=base + 101_000_000 + 5_000_000, now_ns=base + 102_000_000)
    assert clock.rtt_ns == 2_000_000
    assert clock.offset_ns == 5_000_000
    assert clock.to_local(base + 5_000_000) == base
    clock.pong(999, page_ns=0)  # an answer to no ping changes nothing
    assert clock.offset_ns == 5_000_000


def test_a_phone_message_is_checked_clamped_and_stamped_on_this_clock():
    clock = PageClock()
    recv = 2_000_000_000_000
    msg = {
        "seq": 3,
        "t": (recv - 4_000_000) / 1e6,
        "held": True,
        "stick": [2.0, -0.5],
        "lift": 0.25,
        "orientation": [10, 20, 30],
        "gripper": 1.5,
    }
    sample = phone_sample(msg, "abc", clock, recv)
    assert sample.stick == [1.0, -0.5] and sample.gripper == 1.0  # clamped
    assert sample.stamp_ns == recv  # no ping answered yet: the receive time
    clock.offset_ns, clock.rtt_ns = 0, 1_000_000
    assert phone_sample(msg, "abc", clock, recv).stamp_ns == recv - 4_000_000
    assert PhoneSample.check(sample) is None
    for bad, field in [
        ({"t": 1.0}, "seq"),
        ({**msg, "stick": [0.1]}, "stick"),
        ({**msg, "lift": math.nan}, "lift"),
        ({**msg, "orientation": [1, "x", 3]}, "orientation"),
        ({**msg, "xr": [0, 0, 0]}, "xr"),
        ({**msg, "held": "yes", "gripper": True}, "gripper"),
    ]:
        with pytest.raises(ValueError, match=field):
            phone_sample(bad, "abc", clock, recv)


# -- the phone device -----------------------------------------------------------------


def sample(client="a", seq=1, held=True, orientation=(0.0, 0.0, 0.0), **kw) -> PhoneSample:
    return PhoneSample(
        client=client,
        page_seq=seq,
        page_stamp_ns=seq,
        held=held,
        orientation=list(orientation),
        stamp_ns=1000 + seq,
        **kw,
    )


def settled(teleop: PhoneTeleop, t: float) -> dict[str, float]:
    """The axes once the growth limit has caught up (a second later, samples repeated)."""
    teleop.state(t)
    return teleop.state(t + 0.15).axes


def test_each_press_anchors_so_the_arm_never_jumps():
    teleop = PhoneTeleop(PhoneConfig())
    # The phone is turned and tilted when the button goes down: no motion.
    teleop.update(sample(orientation=(50.0, 10.0, -20.0)), now=0.0)
    assert all(v == 0.0 for k, v in teleop.state(0.0).axes.items() if k != "gripper")
    assert teleop.state(0.0).buttons == {"enable": True}
    # Turned 20 more degrees about the vertical (counter-clockwise seen from above), tilted
    # as it is: yaw left, and only yaw.
    teleop.update(sample(seq=2, orientation=(70.0, 10.0, -20.0)), now=0.1)
    axes = settled(teleop, 0.1)
    assert axes["yaw"] == pytest.approx((20 - 3) / (30 - 3), abs=1e-6)
    assert abs(axes["roll"]) < 1e-6 and abs(axes["pitch"]) < 1e-6
    # Released: zero at once; pressed again where it is now: zero again (a new anchor).
    teleop.update(sample(seq=3, held=False, orientation=(70.0, 10.0, -20.0)), now=0.15)
    assert teleop.state(0.15).axes["yaw"] == 0.0
    teleop.update(sample(seq=4, orientation=(70.0, 10.0, -20.0)), now=0.2)
    assert settled(teleop, 0.2)["yaw"] == 0.0


@pytest.mark.parametrize(
    ("orientation", "axis", "sign"),
    [
        ((0.0, 0.0, 20.0), "roll", 1),  # gamma: about the phone's y, the robot's x
        ((0.0, 20.0, 0.0), "pitch", -1),  # beta: its top up, about the robot's -y
        ((-20.0, 0.0, 0.0), "yaw", -1),
    ],
)
def test_turning_the_phone_turns_the_robot_about_the_matching_axis(orientation, axis, sign):
    teleop = PhoneTeleop(PhoneConfig())
    teleop.update(sample(orientation=(0.0, 0.0, 0.0)), now=0.0)
    teleop.update(sample(seq=2, orientation=orientation), now=0.05)
    axes = settled(teleop, 0.05)
    assert math.copysign(1, axes[axis]) == sign and abs(axes[axis]) > 0.5
    others = [a for a in ("roll", "pitch", "yaw") if a != axis]
    assert all(abs(axes[a]) < 1e-6 for a in others), axes


def test_the_stick_and_lift_translate_and_full_tilt_saturates():
    teleop = PhoneTeleop(PhoneConfig())
    teleop.update(sample(orientation=(0.0, 0.0, 0.0), stick=[0.5, 1.0], lift=-0.25), now=0.0)
    axes = settled(teleop, 0.0)
    assert (axes["x"], axes["y"], axes["z"]) == (1.0, -0.5, -0.25)
    teleop.update(sample(seq=2, orientation=(0.0, 0.0, 40.0)), now=0.03)
    teleop.update(sample(seq=3, orientation=(0.0, 0.0, 80.0)), now=0.05)  # each step < 60
    assert settled(teleop, 0.05)["roll"] == 1.0 and teleop.jumps == 0


def test_a_phone_without_motion_sensors_drives_with_the_stick():
    teleop = PhoneTeleop(PhoneConfig(max_axis_rate=10.0))
    for i in range(10):  # 50 Hz for 0.2 s, the stick pushed halfway up, no orientation
        teleop.update(sample(seq=i + 1, orientation=(), stick=[0.0, 0.5]), now=i * 0.02)
        axes = teleop.state(i * 0.02).axes
    assert axes["x"] == 0.5 and axes["yaw"] == 0.0
    # The sensor's first reading mid-press anchors the turn there: no jump.
    teleop.update(sample(seq=11, orientation=(40.0, 0.0, 0.0), stick=[0.0, 0.5]), now=0.22)
    axes = settled(teleop, 0.22)
    assert axes["yaw"] == 0.0 and axes["x"] == 0.5


def test_silence_for_the_hold_timeout_holds_and_a_later_sample_re_anchors():
    teleop = PhoneTeleop(PhoneConfig(hold_timeout_s=0.2))
    teleop.update(sample(orientation=(0.0, 0.0, 0.0)), now=0.0)
    teleop.update(sample(seq=2, orientation=(25.0, 0.0, 0.0)), now=0.02)
    assert settled(teleop, 0.02)["yaw"] > 0.5
    assert teleop.state(0.21).buttons["enable"] is True  # 190 ms after the last sample
    state = teleop.state(0.23)  # 210 ms: the arm holds
    assert state.buttons["enable"] is False and state.axes["yaw"] == 0.0
    assert state.connected is True  # a second of silence before it says disconnected
    assert teleop.state(1.1).connected is False
    # Samples come back, the phone turned further: a new anchor, not a jump.
    teleop.update(sample(seq=9, orientation=(40.0, 0.0, 0.0)), now=1.2)
    assert settled(teleop, 1.2)["yaw"] == 0.0


def test_a_glitch_re_anchors_and_an_axis_grows_at_a_bounded_rate():
    teleop = PhoneTeleop(PhoneConfig(max_axis_rate=10.0))
    teleop.update(sample(orientation=(0.0, 0.0, 0.0)), now=0.0)
    teleop.update(sample(seq=2, orientation=(30.0, 0.0, 0.0)), now=0.01)
    assert teleop.state(0.01).axes["yaw"] <= 0.1 + 1e-9  # 10/s for 10 ms
    assert teleop.state(0.06).axes["yaw"] == pytest.approx(0.6)
    teleop.update(sample(seq=3, orientation=(120.0, 0.0, 0.0)), now=0.07)  # 90 degrees at once
    assert teleop.jumps == 1 and teleop.state(0.07).axes["yaw"] == 0.0


def test_one_page_drives_at_a_time():
    teleop = PhoneTeleop(PhoneConfig())
    teleop.update(sample("a", orientation=(0.0, 0.0, 0.0)), now=0.0)
    teleop.update(sample("b", orientation=(0.0, 0.0, 0.0), stick=[1.0, 0.0]), now=0.01)
    assert settled(teleop, 0.01)["y"] == 0.0  # b's stick is ignored while a holds
    teleop.update(sample("a", seq=2, held=False), now=0.02)
    teleop.update(sample("b", seq=2, orientation=(0.0, 0.0, 0.0), stick=[1.0, 0.0]), now=0.03)
    assert settled(teleop, 0.03)["y"] == -1.0  # a let go: b drives


def test_a_webxr_pose_translates_from_its_anchor():
    teleop = PhoneTeleop(PhoneConfig(xr_full_m=0.1))
    still = [0.0, 1.5, 0.0, 1.0, 0.0, 0.0, 0.0]
    teleop.update(sample(orientation=(), xr_pose=still), now=0.0)
    # 5 cm away from the user (-z in WebXR) is forward; 2 cm right is the robot's -y.
    moved = [0.02, 1.5, -0.05, 1.0, 0.0, 0.0, 0.0]
    teleop.update(sample(seq=2, orientation=(), xr_pose=moved), now=0.05)
    axes = settled(teleop, 0.05)
    assert axes["x"] == pytest.approx(0.5) and axes["y"] == pytest.approx(-0.2)
    assert abs(axes["z"]) < 1e-9
