"""CURVE keys of the backend <-> worker link (issue 12): only the holder of the backend's secret key may
command the worker, feed its watchdog or take its trace.

One folder (mode 0700) holds two key pairs in ZeroMQ's certificate format (`zmq.auth`):
    worker.key, worker.key_secret     the worker's (the CURVE server on both of its sockets)
    backend.key, backend.key_secret   the backend's (the only client the worker's ZAP handler lets in)
Secret files are 0600. `til serve` makes the folder on first start (DATA/worker-keys) and hands it to the
worker it spawns; a worker on another host gets a copy of the folder (`til worker --serve --keys DIR`).

Why CURVE and not an ipc:// socket in a 0700 folder: the same code then serves the local default and a
worker on the real-time target across the lab network, and the trace is encrypted on the wire as well.
A peer without the keys fails the handshake: it is never sent a reply, a trace block or an event, and
nothing it sends reaches the worker's handler.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path
from typing import NamedTuple

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

NAMES = ("worker", "backend")


class LinkKeys(NamedTuple):
    folder: Path
    worker_public: bytes
    worker_secret: bytes | None   # None on the backend's side of a remote worker (not needed there)
    backend_public: bytes
    backend_secret: bytes | None  # None on a remote worker's side (not needed there)


def ensure(folder: str | Path) -> LinkKeys:
    """The keys in `folder`, made first if it holds none (an empty folder, e.g. a fresh container volume, is
    taken over and closed to 0700). Two processes making them at once are serialised by a lock on the folder."""
    folder = Path(folder)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if not any((folder / f"{n}.key{s}").exists() for n in NAMES for s in ("", "_secret")):
            os.chmod(folder, 0o700)
            old = os.umask(0o077)  # the secret files are never readable by others, not even for a moment
            try:
                for name in NAMES:
                    zmq.auth.create_certificates(str(folder), name)
            finally:
                os.umask(old)
    finally:
        os.close(fd)
    return load(folder)


def load(folder: str | Path) -> LinkKeys:
    """The keys in `folder`; ValueError naming what is missing or readable by others."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"worker link keys: {folder} is not a folder (til serve makes it on first start)")
    if folder.stat().st_mode & 0o077:
        raise ValueError(f"worker link keys: {folder} is open to other users (chmod 700 {folder})")
    keys = {}
    for name in NAMES:
        public = folder / f"{name}.key"
        secret = folder / f"{name}.key_secret"
        if secret.exists():
            if secret.stat().st_mode & 0o077:
                raise ValueError(f"worker link keys: {secret} is readable by others (chmod 600 {secret})")
            keys[name] = zmq.auth.load_certificate(str(secret))
        elif public.exists():
            keys[name] = (zmq.auth.load_certificate(str(public))[0], None)
        else:
            raise ValueError(f"worker link keys: {public} is missing")
    return LinkKeys(folder, keys["worker"][0], keys["worker"][1], keys["backend"][0], keys["backend"][1])


class _OnlyTheBackend:
    """The ZAP handler's credentials check: one client key is let in."""

    def __init__(self, backend_public: bytes):
        self.key = backend_public

    def callback(self, domain: str, key: bytes) -> bool:
        return key == self.key


def serve_with(sock: zmq.Socket, keys: LinkKeys) -> None:
    """Make `sock` a CURVE server with the worker's keys (before it binds)."""
    if keys.worker_secret is None:
        raise ValueError(f"worker link keys: {keys.folder}/worker.key_secret is needed to serve")
    sock.curve_secretkey = keys.worker_secret
    sock.curve_publickey = keys.worker_public
    sock.curve_server = True


def connect_with(sock: zmq.Socket, keys: LinkKeys) -> None:
    """Make `sock` a CURVE client with the backend's keys (before it connects)."""
    if keys.backend_secret is None:
        raise ValueError(f"worker link keys: {keys.folder}/backend.key_secret is needed to connect")
    sock.curve_secretkey = keys.backend_secret
    sock.curve_publickey = keys.backend_public
    sock.curve_serverkey = keys.worker_public


class Gate(contextlib.AbstractContextManager):
    """The worker's ZAP handler (a thread of zmq's): only the backend's public key passes the handshake."""

    def __init__(self, keys: LinkKeys, context: zmq.Context | None = None):
        self._auth = ThreadAuthenticator(context or zmq.Context.instance())
        self._auth.start()
        self._auth.configure_curve_callback("*", _OnlyTheBackend(keys.backend_public))

    def close(self) -> None:
        self._auth.stop()

    def __exit__(self, *exc) -> None:
        self.close()
