"""NaN and Infinity are refused where JSON is parsed (issue 12): Python's json.loads, which FastAPI parses
bodies with, takes the tokens `NaN`, `Infinity` and `-Infinity`, and turns a number beyond the float range
(1e400) into inf. None of them is a value any route takes: a NaN grade blinds the limits (NaN < lo and NaN > hi
are both false), and one echoed in a 422 made the error response itself fail (a 500).

`FiniteJSON` is a plain ASGI middleware in front of every route: a JSON body with such a value is answered
422 in FastAPI's shape, `loc` naming the field (["body", "scenario", "output_hold", 1, 1]); any other body
goes on to the route byte for byte.
"""

from __future__ import annotations

import json
import math
import re
import sys
from email.message import Message

from starlette.responses import JSONResponse

# a body without one of these cannot hold a non-finite value: the common body is passed on after one regex
# scan instead of a second parse. Exponents of 3+ digits and 309+ digit runs are the only ways to overflow
# a float (max 1.8e308); NaN/Infinity inside strings match too and are then found harmless by the parse.
_SUSPECT = re.compile(rb"NaN|Infinity|[eE][+]?\d{3}|\d{309}")
MESSAGE = "must be a finite number (NaN, Infinity and numbers beyond the float range, ±1.8e308, are refused)"


class _Bad:
    """Stands in for a refused value in the parsed document, keeping its text for the error."""

    def __init__(self, text: str):
        self.text = text


def _number(text: str):
    v = float(text)
    return v if math.isfinite(v) else _Bad(text)


def _integer(text: str):
    # an integer is exact in Python, but every route's number is a float or a bounded id: one beyond the
    # float range is no value anywhere, and as a float it would be inf
    return _Bad(text) if len(text.lstrip("-")) > 308 and abs(int(text)) > sys.float_info.max else int(text)


def nonfinite(body: bytes) -> list[dict]:
    """FastAPI-shaped errors for every non-finite number in a JSON document (empty when there is none, or when
    it is not JSON at all: the route's own parsing answers that)."""
    if not _SUSPECT.search(body):
        return []
    try:
        doc = json.loads(body, parse_constant=_Bad, parse_float=_number, parse_int=_integer)
    except ValueError:
        return []
    out: list[dict] = []
    stack: list[tuple[list, object]] = [(["body"], doc)]
    while stack:
        loc, v = stack.pop()
        if isinstance(v, _Bad):
            out.append({"type": "finite_number", "loc": loc, "msg": MESSAGE, "input": v.text})
        elif isinstance(v, dict):
            stack.extend(([*loc, k], x) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend(([*loc, i], x) for i, x in enumerate(v))
    return sorted(out, key=lambda e: [str(p) for p in e["loc"]])


def _is_json(headers: list[tuple[bytes, bytes]]) -> bool:
    """As FastAPI decides it: no content type, or application/json or application/*+json."""
    ctype = next((v.decode("latin-1") for k, v in headers if k == b"content-type"), None)
    if not ctype:
        return True
    m = Message()
    m["content-type"] = ctype
    sub = m.get_content_subtype()
    return m.get_content_maintype() == "application" and (sub == "json" or sub.endswith("+json"))


class FiniteJSON:
    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS") or not _is_json(scope["headers"]):
            return await self.app(scope, receive, send)
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > self.max_bytes:  # a chunked body has no length for app.py's limit to refuse it by
                detail = f"request body larger than {self.max_bytes} bytes"
                return await JSONResponse({"detail": detail}, status_code=413)(scope, receive, send)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        errors = nonfinite(body)
        if errors:
            return await JSONResponse({"detail": errors}, status_code=422)(scope, receive, send)
        sent = False

        async def replay():
            nonlocal sent
            if sent:
                return await receive()  # http.disconnect, when it comes
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        await self.app(scope, replay, send)
