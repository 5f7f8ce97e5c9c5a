"""MAVLink 2 signing on a loopback link: signed frames accepted; unsigned, forged and replayed refused."""

import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge.clock import MonotonicClock
from bridge.config import LinkConfig
from bridge.link import MavlinkLink
from bridge.signing import SignatureGuard, SigningKeyError, load_signing_key, signing_timestamp_now
from bridge.sim_autopilot import FakeAutopilot
from bridge.telemetry import vehicle_heartbeat

KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
CLOCK = MonotonicClock()


def wait_until(predicate, timeout_s, what):
    deadline_s = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline_s:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def frame(msg, *, key=None, timestamp=None, system=1, component=1):
    """`msg` packed as `system` would, signed with `key` at `timestamp` (10 us units), or unsigned."""
    packer = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        packer.signing.secret_key = key
        packer.signing.sign_outgoing = True
        packer.signing.timestamp = timestamp
    return bytes(msg.pack(packer))


@pytest.fixture
def signed_pair():
    """A signed fake autopilot and a signed bridge link that has seen its first HEARTBEAT."""
    autopilot = FakeAutopilot(heartbeat_period_s=0.05, signing_key=KEY)
    link = MavlinkLink.open(LinkConfig(usv=0, url=autopilot.url, target_system=1), clock=CLOCK, signing_key=KEY)
    link.send_heartbeat()
    link.wait_heartbeat(2.0)
    yield autopilot, link
    link.close()
    autopilot.close()


def test_key_file_must_hold_32_bytes(tmp_path):
    good, short = tmp_path / "good.key", tmp_path / "short.key"
    good.write_bytes(KEY)
    short.write_bytes(KEY[:16])
    assert load_signing_key(good) == KEY
    with pytest.raises(SigningKeyError, match=r"short\.key: 16 bytes, a MAVLink 2 key is 32 raw bytes"):
        load_signing_key(short)
    with pytest.raises(SigningKeyError, match=r"missing\.key: No such file"):
        load_signing_key(tmp_path / "missing.key")


def test_signed_link_accepts_signed_frames_both_ways(signed_pair):
    autopilot, link = signed_pair
    link.send(mavlink2.MAVLink_manual_control_message(1, 32767, 0, 250, 32767, 0))
    got = autopilot.wait_for(lambda m: m.get_type() == "MANUAL_CONTROL", 2.0, "MANUAL_CONTROL").msg
    assert got.z == 250 and got.get_signed()
    assert all(r.msg.get_signed() for r in autopilot.received)
    assert autopilot.signing.counts.refused == 0 and link.signing_counts.refused == 0


def test_unsigned_bridge_is_refused_by_a_signed_autopilot():
    with FakeAutopilot(heartbeat_period_s=0.05, signing_key=KEY) as autopilot:
        link = MavlinkLink.open(LinkConfig(usv=0, url=autopilot.url, target_system=1), clock=CLOCK)
        try:
            for _ in range(3):
                link.send_heartbeat()
            wait_until(lambda: autopilot.signing.counts.unsigned == 3, 2.0, "3 unsigned refusals")
            assert autopilot.received == []
        finally:
            link.close()


def statustext(text):
    return mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_INFO, text.encode())


def texts_after_a_genuine_one(autopilot, link):
    """Send a signed STATUSTEXT; once it is in, every frame sent before it has been judged."""
    autopilot.send(statustext("genuine"))
    wait_until(lambda: "genuine" in [s.text for s in link.statustexts], 2.0, "the genuine STATUSTEXT")
    return [s.text for s in link.statustexts]


def test_unsigned_frames_are_refused_and_counted(signed_pair):
    autopilot, link = signed_pair
    autopilot.send_raw(frame(statustext("unsigned")))
    assert texts_after_a_genuine_one(autopilot, link) == ["genuine"]
    assert (link.signing_counts.unsigned, link.signing_counts.refused) == (1, 1)


def test_forged_frames_are_refused_and_counted(signed_pair):
    autopilot, link = signed_pair
    autopilot.send_raw(frame(statustext("forged"), key=WRONG_KEY, timestamp=signing_timestamp_now()))
    assert texts_after_a_genuine_one(autopilot, link) == ["genuine"]
    assert (link.signing_counts.bad_signature, link.signing_counts.refused) == (1, 1)


def test_replayed_frames_are_refused_and_counted(signed_pair):
    autopilot, link = signed_pair
    texts_after_a_genuine_one(autopilot, link)
    autopilot.send_raw(autopilot.sent_frames[-1])
    wait_until(lambda: link.signing_counts.replayed == 1, 2.0, "the replay's refusal")
    assert [s.text for s in link.statustexts] == ["genuine"]


def test_forged_future_timestamp_does_not_lock_out_the_vehicle(signed_pair):
    autopilot, link = signed_pair
    # Claims the vehicle's stream (link 0, system 1, component 1) a day ahead.
    future = signing_timestamp_now() + 24 * 3600 * 100_000
    autopilot.send_raw(frame(statustext("forged"), key=WRONG_KEY, timestamp=future))
    assert texts_after_a_genuine_one(autopilot, link) == ["genuine"]
    autopilot.mode = 5  # and the vehicle's heartbeats, signed with its own clock, still count
    wait_until(lambda: link.heartbeat.custom_mode == 5, 2.0, "a HEARTBEAT in mode 5")
    assert (link.signing_counts.bad_signature, link.signing_counts.replayed) == (1, 0)


def test_pymavlink_alone_is_locked_out_by_the_same_frame():
    """Why the guard exists: pymavlink 2.4.50 stores the forged timestamp before checking the signature."""
    now = signing_timestamp_now()
    forged = frame(vehicle_heartbeat(mode=7, armed=True), key=WRONG_KEY, timestamp=now + 24 * 3600 * 100_000)
    genuine = frame(vehicle_heartbeat(mode=5, armed=True), key=KEY, timestamp=now + 1)

    def receiver(guarded):
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        mav.signing.secret_key = KEY
        mav.signing.timestamp = now
        mav.signing.allow_unsigned_callback = lambda mav, msg_id: False
        if guarded:
            SignatureGuard(KEY).install(mav, initial_timestamp=now)
        return [m.get_type() for m in mav.parse_buffer(forged + genuine)]

    assert receiver(guarded=False) == ["BAD_DATA", "BAD_DATA"]
    assert receiver(guarded=True) == ["BAD_DATA", "HEARTBEAT"]


@pytest.mark.parametrize("vehicle_key, counts", [
    (WRONG_KEY, "bad signature {n}, unsigned 0, replayed 0"),
    (None, "bad signature 0, unsigned {n}, replayed 0"),
], ids=["another key", "unsigned"])
def test_a_heartbeat_time_out_says_the_vehicle_was_refused_for_its_signature(vehicle_key, counts):
    from bridge.link import HeartbeatTimeout

    with FakeAutopilot(heartbeat_period_s=0.05, signing_key=vehicle_key) as autopilot:
        url = autopilot.url
        link = MavlinkLink.open(LinkConfig(usv=0, url=url, target_system=1), clock=CLOCK, signing_key=KEY)
        try:
            link.send_heartbeat()
            with pytest.raises(HeartbeatTimeout) as info:
                link.wait_heartbeat(0.5)
            refused = link.signing_counts.refused
        finally:
            link.close()
    assert refused >= 3  # 0.5 s of heartbeats every 0.05 s
    assert str(info.value).startswith(f"{url}: no HEARTBEAT from system 1 component 1 within 0.5 s; ")
    # Counted when the error was made: the frames refused up to then.
    message = str(info.value)
    n = int(message.split("; ")[1].split(" ")[0])
    assert 3 <= n <= refused
    assert message.endswith(f"{n} frames from the vehicle refused: {counts.format(n=n)}; check the signing key")


def test_a_heartbeat_time_out_without_refusals_says_nothing_of_signing():
    from bridge.link import HeartbeatTimeout

    with FakeAutopilot(send_heartbeats=False, signing_key=KEY) as silent:
        link = MavlinkLink.open(LinkConfig(usv=0, url=silent.url, target_system=1), clock=CLOCK, signing_key=KEY)
        try:
            link.send_heartbeat()
            with pytest.raises(HeartbeatTimeout, match=r"within 0\.3 s$"):
                link.wait_heartbeat(0.3)
        finally:
            link.close()


def test_a_bridge_without_the_key_of_a_signing_vehicle_is_told_to_give_it():
    """As ArduPilot does off its channel 0: the vehicle signs, ignores the unsigned requests, and every
    start step times out; the error says why instead of blaming the vehicle's firmware."""
    from bridge.config import BridgeConfig
    from bridge.connection import SigningRequired
    from bridge.stream import BridgeStartError, start_links

    with FakeAutopilot(heartbeat_period_s=0.05, signing_key=KEY) as autopilot:
        link = MavlinkLink.open(LinkConfig(usv=0, url=autopilot.url, target_system=1), clock=CLOCK)
        config = BridgeConfig(profile="ardupilot-guided", links=(link.config,), command_ack_timeout_s=0.2,
                              command_attempts=2, heartbeat_timeout_s=2.0)
        try:
            link.send_heartbeat()  # refused, but over UDP it tells the fake where the bridge is
            with pytest.raises(BridgeStartError) as info:
                start_links([link], config)
        finally:
            link.close()
    error = info.value.errors[0]
    assert isinstance(error, SigningRequired)
    assert "the vehicle signs its frames" in str(error) and "give the bridge its signing key" in str(error)
    assert autopilot.signing.counts.unsigned >= 2  # the parameter requests it refused
