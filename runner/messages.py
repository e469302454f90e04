"""The one format of an error line on the command line: ``prog: error: message``, one line of at
most :data:`LINE_LIMIT` characters, a long value inside it elided (docs/cli.md, "Exit codes
and errors"). Both console scripts print their errors through :func:`error_line`."""

from __future__ import annotations

import re
import sys

__all__ = ["LINE_LIMIT", "error_line", "elide", "fidelity_note", "say"]

#: the most characters an error line has
LINE_LIMIT = 300
#: a bracketed, braced or quoted value this long is shortened to its ends
_VALUE_LIMIT = 48
_VALUE = re.compile(r"\[[^\[\]]*\]|\([^()]*\)|\{[^{}]*\}|'[^']*'|\"[^\"]*\"")


def _short(match: re.Match) -> str:
    text = match.group(0)
    if len(text) <= _VALUE_LIMIT:
        return text
    return f"{text[:20]}…<{len(text):,} characters>…{text[-6:]}"


def elide(message: str, limit: int = LINE_LIMIT) -> str:
    """``message`` on one line of at most ``limit`` characters: long values (a list, a quoted
    text) shortened to their ends first, then the middle of the line if still too long."""
    text = " ".join(str(message).split())
    for _ in range(4):  # innermost values first: a list of long lists, then the outer list
        if len(text) > limit:
            text = _VALUE.sub(_short, text)
    if len(text) <= limit:
        return text
    head = (limit - 5) * 2 // 3
    return f"{text[:head]} … {text[-(limit - 5 - head):]}"


def say(line: str, *, err: bool = False) -> None:
    """Print one line of a command's output, flushed: on stderr with ``err``, else stdout."""
    print(line, file=sys.stderr if err else sys.stdout, flush=True)


def error_line(prog: str, message: str) -> str:
    """``prog: error: message`` as one line of at most :data:`LINE_LIMIT` characters."""
    prefix = f"{prog}: error: "
    return prefix + elide(message, LINE_LIMIT - len(prefix))


def fidelity_note(fidelities) -> str:
    """`` at fidelity F`` (one name or several) for a result line, and at thesis that the
    virtual input w is applied (docs/architecture.md); ``""`` for none known."""
    names = sorted({fidelities} if isinstance(fidelities, str) else
                   {f for f in fidelities if f})
    if not names:
        return ""
    w = " (the virtual input w applied)" if names == ["thesis"] else (
        " (at thesis the virtual input w applied)" if "thesis" in names else "")
    return (f" at fidelit{'y' if len(names) == 1 else 'ies'} {', '.join(names)}") + w
