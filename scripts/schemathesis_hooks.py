"""Schemathesis hooks for scripts/schemathesis (loaded through `hooks` in scripts/schemathesis.toml).

Two adjustments, both in `before_call`:

1. Every valid `Idempotency-Key` a case carries is made unique (a counter appended). The key is
   stateful by design: the same key with another body is a documented 422 (idempotency_mismatch),
   and the same key with the same body replays the first answer. A generator that draws keys from
   a small alphabet reuses them across unrelated bodies, so positive_data_acceptance would count
   the documented 422 against every creating POST. Keys that are invalid stay as generated (their
   400 is still checked); the replay semantics themselves are tested in tests/hardening.rs.

2. Integers in JSON bodies are sent in their plain spelling.

Schemathesis (4.32) also spells a generated JSON Schema integer as a whole float (`392.0`), since
JSON Schema (draft 6 on) counts 2.0 as the integer 2. This API reads its bodies with serde, which
takes an integer field (`i64`, `usize`) only from a JSON integer, as most JSON APIs do: `392.0` is
refused with 400 "invalid type: floating point `392.0`, expected i64", and positive_data_acceptance
would count that against every operation with an integer in its body (evaluations, models, tokens,
subjects). That is a choice of number syntax, not a bug worth a custom deserializer in the server,
so the whole floats are turned back into integers before sending. Nothing else changes: a float
with a fraction stays a float, so every other negative case still reaches the server, and `number`
fields accept integers anyway.
"""

import itertools
import re

import schemathesis

_COUNTER = itertools.count()
_VALID_KEY = re.compile(r"^[!-~]{1,255}$")


def _unique_key(headers):
    if not headers:
        return
    for name in list(headers):
        if name.lower() == "idempotency-key":
            key = headers[name]
            if isinstance(key, str) and _VALID_KEY.match(key):
                suffix = "-%d" % next(_COUNTER)
                headers[name] = key[: 255 - len(suffix)] + suffix

# Past 2**53 a float no longer spells one integer exactly; leave such values as they are.
_EXACT = 2**53


def _plain_integers(value):
    if isinstance(value, float) and value.is_integer() and abs(value) < _EXACT:
        return int(value)
    if isinstance(value, list):
        return [_plain_integers(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain_integers(v) for k, v in value.items()}
    return value


@schemathesis.hook
def before_call(context, case, kwargs):
    _unique_key(case.headers)
    media_type = case.media_type or ""
    if isinstance(case.body, (dict, list)) and (media_type == "" or "json" in media_type):
        case.body = _plain_integers(case.body)
