"""Verifier: forged, altered, replayed, cross-mission, oversized or skewed frames are
dropped and counted; the keyring loads and refuses bad files."""

from __future__ import annotations

import pytest

from companion.bus import HybridClock, Keyring
from companion.bus.codec import Kind, State
from companion.bus.security import MAC_LEN, Rejected, Sealer, Verifier
from companion.errors import ConfigError

KEYS = Keyring.generate(["d1", "d2"])


def pair(context="swarm/m1", **kw):
    clock = HybridClock()
    return Sealer("d1", KEYS, context, clock), Verifier(KEYS, context, HybridClock(), **kw)


def reason(verifier, payload, sender="d1", kinds=(Kind.STATE,), retained=False):
    with pytest.raises(Rejected) as err:
        verifier.open(payload, sender, kinds, retained)
    assert verifier.counters.rejected[err.value.reason] >= 1
    return err.value.reason


def test_valid_frame_accepted_once():
    s, v = pair()
    frame = s.seal(Kind.STATE, State((1, 2)))
    head, body = v.open(frame, "d1", (Kind.STATE,))
    assert head.sender == "d1" and body == State((1, 2))
    assert reason(v, frame) == "replayed"
    assert reason(v, frame, retained=True) == "duplicates"  # a retained copy heard again
    assert v.open(s.seal(Kind.STATE, State((1, 3))), "d1", (Kind.STATE,))[1].cell == (1, 3)


def test_forgery_and_tampering():
    s, v = pair()
    frame = bytearray(s.seal(Kind.STATE, State((1, 2))))
    frame[-MAC_LEN - 1] ^= 1  # flip a body bit
    assert reason(v, bytes(frame)) == "unauthenticated"
    wrong_key = Sealer("d1", Keyring.generate(["d1"]), "swarm/m1", HybridClock())
    assert reason(v, wrong_key.seal(Kind.STATE, State((1, 2)))) == "unauthenticated"
    stranger = Sealer("zz", Keyring.generate(["zz"]), "swarm/m1", HybridClock())
    assert reason(v, stranger.seal(Kind.STATE, State((1, 2))), sender="zz") == "unauthenticated"


def test_other_mission_topic_and_kind():
    s_other, _ = pair(context="swarm/m2")
    _, v = pair()
    assert reason(v, s_other.seal(Kind.STATE, State((1, 2)))) == "unauthenticated"
    s, v = pair()
    assert reason(v, s.seal(Kind.STATE, State((1, 2))), sender="d2") == "wrong_topic"
    assert reason(v, s.seal(Kind.STATE, State((1, 2))), kinds=(Kind.EVENTS,)) == "wrong_topic"


def test_size_and_skew():
    s, v = pair(max_payload=2000)
    assert reason(v, b"\x01" * 2001) == "oversized"
    assert reason(v, b"\x01\x01") == "truncated"
    future = s.seal(Kind.STATE, State((1, 2)), stamp_us=HybridClock().now_us() + 3600 * 10**6)
    assert reason(v, future) == "clock_skew"
    # the skewed frame did not poison the replay window
    assert v.open(s.seal(Kind.STATE, State((1, 2))), "d1", (Kind.STATE,))


def test_hlc_is_monotonic_and_follows_remote():
    t = [1000.0]
    clock = HybridClock(wall=lambda: t[0])
    a = clock.now_us()
    t[0] = 999.0  # wall clock steps back
    assert clock.now_us() > a
    assert clock.update(a + 5_000_000)  # a peer 5 s ahead
    assert clock.now_us() > a + 5_000_000
    assert not clock.update(a + 3600 * 10**6)  # an hour ahead: refused


def test_keyring_files(tmp_path):
    p = tmp_path / "keys.toml"
    p.write_text(KEYS.to_toml())
    assert Keyring.from_toml(p).key("d1") == KEYS.key("d1")
    assert Keyring.from_toml(p).key("nobody") is None
    (tmp_path / "bad.toml").write_text("[keys]\nd1 = 'not hex'\n")
    with pytest.raises(ConfigError):
        Keyring.from_toml(tmp_path / "bad.toml")
    with pytest.raises(ConfigError):
        Keyring.from_toml(tmp_path / "missing.toml")
    derived = Keyring.from_secret("a mission secret of 32 bytes...")
    assert derived.key("d9") == Keyring.from_secret("a mission secret of 32 bytes...").key("d9")
    assert derived.key("d9") != derived.key("d8")


def test_bus_config_rejects_bad_options():
    from companion.bus import BusConfig

    cfg = BusConfig.from_dict({"host": "broker.local", "port": 8883, "mission": "quake1"})
    assert cfg.prefix == "swarm/quake1"
    for bad in (
        {"colour": "red"},
        {"scheme": "gossip"},
        {"mission": "a/b"},
        {"port": 0},
        {"digest_period_s": 0},
        {"summary_k": 0},
    ):
        with pytest.raises(ConfigError):
            BusConfig.from_dict(bad)


def test_keyring_file_is_used_by_the_config(tmp_path):
    from companion.bus import BusConfig

    p = tmp_path / "keys.toml"
    p.write_text(KEYS.to_toml())
    assert BusConfig(keyring_file=str(p)).keys().key("d2") == KEYS.key("d2")
    with pytest.raises(ConfigError):
        BusConfig(keyring_file=str(tmp_path / "nope.toml")).keys()


def test_replay_window_accepts_reordering_but_not_copies():
    s, v = pair(window_s=5.0)
    base = HybridClock().now_us()
    frames = [s.seal(Kind.STATE, State((1, i)), stamp_us=base + i * 1_000_000) for i in range(8)]
    for f in (frames[3], frames[1], frames[2], frames[0]):  # reordered within 5 s: accepted
        v.open(f, "d1", (Kind.STATE,))
    assert reason(v, frames[2]) == "replayed"  # a copy
    v.open(frames[7], "d1", (Kind.STATE,))
    assert reason(v, frames[1]) == "replayed"  # 6 s behind the newest: outside the window
    v.open(frames[4], "d1", (Kind.STATE,))  # 3 s behind: still fine
    assert v.counters.rejected["replayed"] == 2
