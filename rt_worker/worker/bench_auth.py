"""Who may talk on the UDP bench link (issue 12): a shared key, a MAC on every datagram, a session per run.

The key: 32 random bytes, written as hex into one file of mode 0600. `til bench-server --key-file PATH`
makes it on its first start (and says so); the worker only reads it (`til worker --bench udp
--bench-key-file PATH`, a copy of the server's file), since a key it made itself could match nothing.
Both sides refuse a key file that other users may read.

Every datagram, control or tick, ends with a tag: HMAC-SHA256 over everything before it, truncated to
16 bytes. 128 bits is what RFC 2104 section 5 and NIST SP 800-107 allow for truncation (at least half
the hash, at least 80 bits); forging one means 2^128 guesses on average, and each guess costs the attacker
a datagram, so a guess never succeeds in practice. The 16 bytes saved per datagram are 12 % of a tick's.

Freshness: the server picks the session id (64 random bits) in its answer to the worker's `hello`; the
`init` must carry that id, which is good for one init only, and every later datagram of the run carries
it too (ticks also carry a sequence number the server accepts only once). A datagram recorded in an
old run, or earlier in this one, is refused. The worker's own `hello` carries a nonce that the challenge
echoes, so it cannot be fed an old challenge either.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import tempfile
from pathlib import Path

KEY_BYTES = 32
TAG_BYTES = 16
CONTROL_MAGIC = b"TILc"
MAX_DATAGRAM = 65507  # the most one UDP datagram over IPv4 carries


class LinkKeyError(ValueError):
    """A link key file that is missing, malformed or readable by others; the message says which."""


def load_key(path: str | Path) -> bytes:
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise LinkKeyError(f"bench link key {path} not found: `til bench-server --key-file {path}` makes one "
                        f"on its first start; give the worker a copy (mode 0600)") from None
    if st.st_mode & 0o077:
        raise LinkKeyError(f"bench link key {path} is open to other users (chmod 600 {path})")
    text = path.read_text().strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise LinkKeyError(f"bench link key {path}: expected {2 * KEY_BYTES} hex digits on one line")
    return key


def ensure_key(path: str | Path) -> tuple[bytes, bool]:
    """The key in `path`, made first if there is none (True then). The file appears complete or not at
    all: written under a temporary name (mkstemp: 0600), then linked into place, which fails if another
    process made one meanwhile (theirs is the key then)."""
    path = Path(path)
    if path.exists():
        return load_key(path), False
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".bench-key-", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(KEY_BYTES) + "\n")
        try:
            os.link(tmp, path)
            made = True
        except FileExistsError:
            made = False
    finally:
        os.unlink(tmp)
    return load_key(path), made


class Mac:
    """HMAC-SHA256 with the key's inner and outer pads hashed once: a tag is two hash copies and ~100
    bytes hashed, 0.7 us instead of the 1.9 us of hmac.digest, which sets the key up on every call."""

    def __init__(self, key: bytes):
        if len(key) != KEY_BYTES:
            raise ValueError(f"a bench link key is {KEY_BYTES} bytes, not {len(key)}")
        block = key.ljust(hashlib.sha256().block_size, b"\0")  # a key shorter than the block: zero-padded (RFC 2104)
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in block))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in block))

    def tag(self, body) -> bytes:
        inner = self._inner.copy()
        inner.update(body)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_BYTES]

    def ok(self, body, tag) -> bool:
        return hmac.compare_digest(self.tag(body), tag)

    def seal(self, msg: dict) -> bytes:
        """A control message as a datagram: magic, JSON, tag."""
        body = CONTROL_MAGIC + json.dumps(msg, separators=(",", ":")).encode()
        if len(body) + TAG_BYTES > MAX_DATAGRAM:
            raise ValueError(f"'{msg.get('op')}' is {len(body)} bytes, more than one datagram carries "
                             f"({MAX_DATAGRAM}); use a shorter scenario or a library cycle by name")
        return body + self.tag(body)

    def open(self, data: bytes) -> bytes | None:
        """The JSON of an authentic control datagram; None for anything else (the caller drops it)."""
        n = len(data) - TAG_BYTES
        if n < len(CONTROL_MAGIC) or data[:len(CONTROL_MAGIC)] != CONTROL_MAGIC or \
                not self.ok(memoryview(data)[:n], memoryview(data)[n:]):
            return None
        return data[len(CONTROL_MAGIC):n]


def nonce() -> int:
    """64 random bits: a hello's nonce or a session id."""
    return secrets.randbits(64)
