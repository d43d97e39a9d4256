"""Bearer tokens with roles viewer < operator < admin. Tokens are random (256 bits), so a plain SHA-256 is
the right hash for them (slow password hashes exist for guessable secrets); only the hash is stored, and the
token itself is shown once, when it is made."""

from __future__ import annotations

import hashlib
import os
import secrets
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
