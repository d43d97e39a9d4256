"""Bearer tokens with roles viewer < operator < admin. Tokens are random (256 bits), so a plain SHA-256 is
the right hash for them (slow password hashes exist for guessable secrets); only the hash is stored, and the
token itself is shown once, when it is made.

Download tickets: a token never goes into a URL (browser and shell history keep URLs). A link that cannot
send a header (a download, the rerun viewer) carries `?ticket=` instead: `<payload>.<HMAC-SHA256>`, base64url,
signed with the server's secret DATA/ticket-key (32 random bytes, mode 0600, made on the first start). The
payload names the run, the file kind, the canonical query (CSV: rate and channels), the token it was made
with and its expiry (TICKET_TTL_S): one file, a few minutes, and dead with its token's revocation."""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db import Token, now
from backend.settings import ROLES


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return "til_" + secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """Who is asking: the token's name is what runs and actions record as their user."""
    token_id: int
    name: str
    role: str

    def may(self, role: str) -> bool:
        return ROLES.index(self.role) >= ROLES.index(role)


def create(session: Session, name: str, role: str, created_by: str | None) -> tuple[Token, str]:
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}")
    token = new_token()
    row = Token(name=name, role=role, token_hash=hash_token(token), created_by=created_by)
    session.add(row)
    session.commit()
    return row, token


def lookup(session: Session, token: str | None) -> Principal | None:
    if not token:
        return None
    row = session.scalar(select(Token).where(Token.token_hash == hash_token(token), Token.revoked_at.is_(None)))
    return None if row is None else Principal(row.id, row.name, row.role)


def revoke(session: Session, token_id: int) -> Token | None:
    row = session.get(Token, token_id)
    if row is not None and row.revoked_at is None:
        row.revoked_at = now()
        session.commit()
    return row


def bootstrap_admin(session: Session, data_dir: Path) -> Path | None:
    """On the first start (no token at all) make an admin token and write it to DATA/admin-token, mode 0600.
    Returns the path when it made one."""
    if session.scalar(select(Token.id).limit(1)) is not None:
        return None
    _, token = create(session, "admin", "admin", None)
    path = data_dir / "admin-token"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # never readable by others, not even briefly
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(path, 0o600)  # an existing file keeps its old mode through O_CREAT
    return path


# ----------------------------------------------------------------------------------------------- tickets

TICKET_TTL_S = 300
KEY_FILE = "ticket-key"


def ticket_key(data_dir: Path) -> bytes:
    """The server's ticket secret, made (0600) on the first call for this data folder."""
    path = data_dir / KEY_FILE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others
    except FileExistsError:
        key = path.read_bytes()
        if len(key) != 32:
            raise RuntimeError(f"{path}: not a ticket key (32 bytes); remove it to make a new one") from None
        return key
    key = secrets.token_bytes(32)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return key


@dataclass(frozen=True)
class Ticket:
    run_id: str
    kind: str
    query: str      # the canonical query it is good for ("" for whole files)
    token_id: int   # the token that made it: revoking the token ends its tickets
    user: str
    expires: int    # Unix time [s]


def _b64(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


def make_ticket(key: bytes, run_id: str, kind: str, query: str, who: Principal) -> tuple[str, Ticket]:
    t = Ticket(run_id, kind, query, who.token_id, who.name, int(time.time()) + TICKET_TTL_S)
    payload = _b64(json.dumps([t.run_id, t.kind, t.query, t.token_id, t.user, t.expires],
                              separators=(",", ":")).encode())
    return f"{payload}.{_b64(hmac.digest(key, payload.encode(), 'sha256'))}", t


def read_ticket(key: bytes, text: str) -> Ticket | None:
    """The ticket, if its signature is the server's and it has not expired; None otherwise."""
    payload, _, sig = text.partition(".")
    try:
        good = hmac.compare_digest(_unb64(sig), hmac.digest(key, payload.encode(), "sha256"))
        t = Ticket(*json.loads(_unb64(payload))) if good else None
    except (ValueError, TypeError):  # not base64, not JSON, not our fields: not a ticket
        return None
    return t if t is not None and t.expires >= time.time() else None


def lookup_id(session: Session, token_id: int) -> Principal | None:
    """The token with this id, unless revoked (a ticket's token)."""
    row = session.get(Token, token_id)
    return None if row is None or row.revoked_at is not None else Principal(row.id, row.name, row.role)
