"""Errors as a user of the command line reads them: one or two lines, the cause first.

Mitsuba and Dr.Jit wrap errors: a failure inside a custom differentiable operation arrives
as "error while performing a custom differentiable operation. (see above)" with the cause
only in the exception chain, and Mitsuba's own messages start with its source position
(``[parser.cpp:451]``). :func:`error_line` digs the cause out, which names the element.
"""
from __future__ import annotations

import re


def error_line(e: BaseException) -> str:
    """One or two lines for an error: its own message and, where it wraps another (Mitsuba's
    and Dr.Jit's "... (see above)" wrappers, ``raise ... from``), the innermost cause, which
    names the element. Mitsuba's ``[file.cpp:123]`` prefixes are dropped."""
    chain, seen = [], set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        chain.append(e)
        e = e.__cause__ or (None if e.__suppress_context__ else e.__context__)
    msgs = []
    for err in chain:
        text = " ".join(ln.strip() for ln in str(err).splitlines() if ln.strip())
        text = re.sub(r"\[[\w./]+\.(cpp|h):\d+\]\s*", "", text)
        text = re.sub(r"\s*\(see above\)\.?", "", text).strip()
        if not text:
            text = type(err).__name__
        if text not in msgs:
            msgs.append(text)
    meaningful = [m for m in msgs if "custom differentiable operation" not in m] or msgs
    if len(meaningful) == 1:
        return meaningful[0]
    return f"{meaningful[-1]}\n  (while: {meaningful[0][:300]})"
