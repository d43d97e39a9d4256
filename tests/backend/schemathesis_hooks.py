"""Schemathesis hooks (SCHEMATHESIS_HOOKS=this file) for tests/backend/test_api_schemathesis.py: its generator
keeps to what JSON Schema allows, so these put in what an attacker sends besides. Any number of a generated
body may become NaN, ±Infinity (serialised as the bare tokens Python's json writes), a number beyond the
float range or a huge integer; any query or path value a huge or non-finite number as text."""

from __future__ import annotations

import copy
import json
import math

import schemathesis
from hypothesis import strategies as st

BODY_EXTREMES = [math.nan, math.inf, -math.inf, 10**400, -(10**400), 1.7976931348623157e308, 2**63, 2**64, -(2**63) - 1]
TEXT_EXTREMES = ["nan", "NaN", "inf", "-Infinity", "1e400", "1e20", "100000000000000000000", "9223372036854775808",
                 "-9223372036854775809", "1" + "0" * 400]


def _numbers(doc, path=()):
    """Paths of every number (not bool) in a JSON document."""
    if isinstance(doc, bool):
        return
    if isinstance(doc, int | float):
        yield path
    elif isinstance(doc, dict):
        for k, v in doc.items():
            yield from _numbers(v, (*path, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _numbers(v, (*path, i))


def _replaced(doc, subs):
    """doc with the values at the paths replaced, as the JSON text Python writes (NaN, Infinity: the bytes are
    sent as they are, where schemathesis's own serialiser would refuse them)."""
    if not subs:
        return doc
    doc = copy.deepcopy(doc)
    for path, value in subs:
        if not path:
            doc = value
            continue
        node = doc
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return json.dumps(doc).encode()


@schemathesis.hook
def flatmap_body(context, body):
    paths = list(_numbers(body))
    if not paths:
        return st.just(body)
    return st.lists(st.tuples(st.sampled_from(paths), st.sampled_from(BODY_EXTREMES)), max_size=3).map(
        lambda subs: _replaced(body, subs))


def _text(values):
    keys = sorted(values or {})
    if not keys:
        return st.just(values)
    return st.dictionaries(st.sampled_from(keys), st.sampled_from(TEXT_EXTREMES), max_size=2).map(
        lambda subs: {**values, **subs})


@schemathesis.hook
def flatmap_query(context, query):
    return _text(query)


@schemathesis.hook
def flatmap_path_parameters(context, path_parameters):
    return _text(path_parameters)
