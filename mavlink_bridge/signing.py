"""MAVLink 2 message signing: the key file and how a parser/packer is set up.

Key file format (the file named in configuration): either exactly 32 raw
bytes, or 64 hexadecimal characters (upper or lower case) optionally
surrounded by whitespace/newlines. Anything else is refused with a
:class:`SigningKeyError` naming the file. A passphrase can be turned into a
key with :func:`key_from_passphrase` (SHA-256, as MAVProxy's
``signing setup`` does); write its ``.hex()`` to the key file.

With a key set, every incoming frame must carry a valid signature from the
same key with a timestamp newer than the last one seen on that stream (and
not older than one minute for a new stream); anything else is dropped by the
parser (pymavlink reports it as ``BAD_DATA`` "Invalid signature"), unless its
message id is listed in ``SigningConfig.accept_unsigned_ids``.
"""

from __future__ import annotations

import hashlib
import string
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

KEY_LENGTH = 32
#: Signing timestamps count 10 microsecond units since 2015-01-01T00:00:00Z.
_EPOCH_2015_S = 1420070400


class SigningKeyError(ValueError):
    """The signing key file is missing or malformed."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"signing key {str(path)!r}: {reason}")
        self.path = str(path)
        self.reason = reason


def key_from_passphrase(passphrase: str) -> bytes:
    """A 32-byte key derived from a passphrase (SHA-256)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(data: bytes, source: str = "<bytes>") -> bytes:
    """A 32-byte key from raw bytes or 64 hex characters (SigningKeyError otherwise)."""
    if len(data) == KEY_LENGTH:
        return bytes(data)
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise SigningKeyError(source, f"expected 32 raw bytes or 64 hex characters, got {len(data)} bytes") from None
    if len(text) == 2 * KEY_LENGTH and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    raise SigningKeyError(source, f"expected 32 raw bytes or 64 hex characters, got {len(data)} bytes")


def load_signing_key(path: Path | str) -> bytes:
    """Read a signing key file (see the module docstring for the format)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(p, f"cannot read: {exc.strerror or exc}") from None
    return parse_key(data, str(p))


@dataclass(frozen=True)
class SigningConfig:
    """How a link signs and checks frames.

    Attributes:
        key: the 32-byte secret key.
        link_id: our signing link id (0-255).
        sign_outgoing: sign everything we send.
        accept_unsigned_ids: message ids accepted without a valid signature
            (e.g. RADIO_STATUS 109 from a radio that cannot sign); empty =
            reject every unsigned or badly signed frame.
    """

    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    accept_unsigned_ids: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LENGTH:
            raise SigningKeyError("<config>", f"key must be {KEY_LENGTH} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link_id must be 0..255, got {self.link_id}")

    @classmethod
    def from_key_file(cls, path: Path | str, **kwargs: Any) -> SigningConfig:
        """A config whose key is read from ``path``."""
        return cls(load_signing_key(path), **kwargs)


def signing_timestamp_now() -> int:
    """The current signing timestamp [10 us since 2015-01-01 UTC] (wall clock, as the protocol defines)."""
    return int((max(time.time(), _EPOCH_2015_S) - _EPOCH_2015_S) * 100_000)


def apply_signing(mav: Any, config: SigningConfig, initial_timestamp: int | None = None) -> None:
    """Set up signing on a pymavlink ``MAVLink`` parser/packer object."""
    accepted = config.accept_unsigned_ids

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        return msg_id in accepted

    mav.signing.secret_key = config.key
    mav.signing.sign_outgoing = config.sign_outgoing
    mav.signing.link_id = config.link_id
    mav.signing.allow_unsigned_callback = allow_unsigned
    mav.signing.timestamp = signing_timestamp_now() if initial_timestamp is None else initial_timestamp


def clear_signing(mav: Any) -> None:
    """Turn signing off on a pymavlink ``MAVLink`` object."""
    mav.signing.secret_key = None
    mav.signing.sign_outgoing = False
    mav.signing.allow_unsigned_callback = None
