"""MAVLink 2 signing: key files, in-memory accept/reject, and a signed link on loopback."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mavlink_bridge.clock import MonotonicClock
from mavlink_bridge.link import CommandPolicy, CommandStatus, HeartbeatTimeout, VehicleLink
from mavlink_bridge.signing import (
    SigningConfig,
    SigningKeyError,
    apply_signing,
    key_from_passphrase,
    load_signing_key,
)
from tests.mavlink_fake import FakeVehicle

KEY = key_from_passphrase("fleet secret")
OTHER = key_from_passphrase("not the fleet secret")
FAST = CommandPolicy(retry_interval_s=0.05, attempts=3)


# -- key files ---------------------------------------------------------------------------


def test_key_file_hex_and_raw(tmp_path: Path) -> None:
    hex_file = tmp_path / "key.hex"
    hex_file.write_text(KEY.hex().upper() + "\n")
    raw_file = tmp_path / "key.bin"
    raw_file.write_bytes(KEY)
    assert load_signing_key(hex_file) == KEY
    assert load_signing_key(raw_file) == KEY
    assert SigningConfig.from_key_file(hex_file, link_id=3).key == KEY


@pytest.mark.parametrize("content", [b"abc", KEY.hex()[:-2].encode(), b"zz" * 32, b"\xff" * 31])
def test_bad_key_file_names_the_file(tmp_path: Path, content: bytes) -> None:
    f = tmp_path / "bad.key"
    f.write_bytes(content)
    with pytest.raises(SigningKeyError, match=r"bad\.key.*32 raw bytes or 64 hex"):
        load_signing_key(f)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match="nope.key.*cannot read"):
        load_signing_key(tmp_path / "nope.key")
    with pytest.raises(SigningKeyError, match="32 bytes"):
        SigningConfig(b"short")


# -- in memory: two MAVLink objects ------------------------------------------------------


class _Buf:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, b: bytes) -> None:
        self.frames.append(bytes(b))


def _sender(key: bytes | None) -> tuple[object, _Buf]:
    buf = _Buf()
    mav = mavlink2.MAVLink(buf, srcSystem=1, srcComponent=1)
    if key is not None:
        apply_signing(mav, SigningConfig(key))
    return mav, buf


def _receiver(config: SigningConfig) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    apply_signing(mav, config)
    return mav


def _types(rx: mavlink2.MAVLink, frames: list[bytes]) -> list[str]:
    out: list[str] = []
    for f in frames:
        out.extend(m.get_type() for m in rx.parse_buffer(f) or [])
    return out


def test_signed_accepted_unsigned_wrong_key_and_replay_rejected() -> None:
    good, gbuf = _sender(KEY)
    bad, bbuf = _sender(OTHER)
    plain, pbuf = _sender(None)
    for m in (good, bad, plain):
        m.heartbeat_send(2, 12, 0, 0, 3)  # type: ignore[attr-defined]
    assert gbuf.frames[0][2] & 0x01  # incompat flag: signed
    assert not pbuf.frames[0][2] & 0x01
    rx = _receiver(SigningConfig(KEY))
    assert _types(rx, gbuf.frames) == ["HEARTBEAT"]
    assert _types(rx, bbuf.frames) == ["BAD_DATA"]
    assert _types(rx, pbuf.frames) == ["BAD_DATA"]
    assert _types(rx, gbuf.frames) == ["BAD_DATA"]  # replayed: timestamp not newer
    assert rx.signing.goodsig_count == 1 and rx.signing.reject_count == 3


def test_accept_unsigned_ids_only_for_listed_messages() -> None:
    plain, pbuf = _sender(None)
    plain.radio_status_send(200, 180, 50, 0, 0, 0, 0)  # type: ignore[attr-defined]
    plain.heartbeat_send(2, 12, 0, 0, 3)  # type: ignore[attr-defined]
    rx = _receiver(SigningConfig(KEY, accept_unsigned_ids=frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})))
    assert _types(rx, pbuf.frames) == ["RADIO_STATUS", "BAD_DATA"]


# -- over loopback UDP -------------------------------------------------------------------


def _link(key: bytes | None) -> VehicleLink:
    signing = None if key is None else SigningConfig(key, link_id=1)
    return VehicleLink("udpin:127.0.0.1:0", clock=MonotonicClock(), signing=signing, command_policy=FAST)


def test_signed_link_works_both_ways() -> None:
    link = _link(KEY)
    try:
        with FakeVehicle(gcs_address=link.local_address, signing_key=KEY) as fv:
            status = link.wait_heartbeat(2.0)
            assert status.autopilot.value == "px4"
            res = link.arm()
            assert res.ok and res.attempts == 1
            assert fv.commands and all(c.get_signed() for c in fv.commands)
            assert fv.rejected == 0
        assert link.signing_counters["good"] > 0 and link.stats.bad_signature == 0
    finally:
        link.close()


@pytest.mark.parametrize("vehicle_key", [None, OTHER], ids=["unsigned", "wrong-key"])
def test_unsigned_or_wrong_key_vehicle_rejected(vehicle_key: bytes | None) -> None:
    link = _link(KEY)
    try:
        with FakeVehicle(gcs_address=link.local_address, signing_key=vehicle_key):
            with pytest.raises(HeartbeatTimeout):
                link.wait_heartbeat(0.4)
            assert link.stats.bad_signature > 0 and link.stats.received == 0
            assert link.signing_counters["rejected"] > 0
    finally:
        link.close()


def test_vehicle_rejects_gcs_with_wrong_key() -> None:
    # The vehicle signs with KEY and checks incoming frames; the GCS signs with OTHER.
    link = _link(None)
    try:
        with FakeVehicle(gcs_address=link.local_address, signing_key=KEY) as fv:
            link.wait_heartbeat(2.0)  # a GCS without a key still parses signed frames
            link.setup_signing(SigningConfig(OTHER))
            res = link.arm()
            assert res.status is CommandStatus.TIMEOUT  # every attempt dropped by the vehicle
            assert fv.rejected >= 3 and not fv.commands
    finally:
        link.close()
