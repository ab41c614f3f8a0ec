"""Reading TOML values (stdlib ``tomllib``) and writing plain data back as TOML (tomli-w).

The writer covers what scenarios hold: tables, arrays of tables, strings, booleans, integers, floats
(``inf`` included) and lists, with any key (non-ASCII and spaces quoted). A resolved scenario written
with :func:`dumps` loads back to the identical scenario.

The reader is bounded: every scenario, fault file and ``--set`` value goes through :func:`read_text`,
:func:`parse_document` or :func:`parse_value`, which refuse text longer than :data:`MAX_TEXT_BYTES` and
arrays or tables nested deeper than :data:`MAX_NESTING` with a one-line
:class:`~fcswarm.errors.ScenarioError`, before ``tomllib`` (which recurses once per level) can run out
of stack.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

from fcswarm.errors import ScenarioError

MAX_TEXT_BYTES = 1 << 20
"""The largest scenario or fault file, and the most ``--set`` text, read: 1 MiB. The shipped scenarios
are under 5 KiB and a generated swarm of :data:`fcswarm.config.scenario.MAX_AGENTS` agents written out by
:func:`dumps` about 250 KiB; a file is read only up to this size, so ``/dev/zero`` or a huge file cannot
exhaust memory."""

MAX_NESTING = 16
"""The deepest nesting of arrays, inline tables and tables accepted. The deepest in a real scenario is 4
containers, 3 of them brackets (``[hardware]`` > ``vehicles = [`` > ``{ ...`` > ``decks = [...]``);
Python 3.11's ``tomllib`` parses nested values recursively and exhausts the default recursion limit at
a few hundred levels, with a traceback of thousands of lines."""

_TOKEN = re.compile(
    r'"""(?:\\[\s\S]|[^\\])*?"""(?!")'  # multi-line basic string (it may end in up to 5 quotes)
    r"|'''[\s\S]*?'''(?!')"  # multi-line literal string
    r'|"(?:\\.|[^"\\\n])*"'  # basic string
    r"|'[^'\n]*'"  # literal string
    r"|#[^\n]*"  # comment
    r"|[\[\]{}]"  # what nests
)


def one_line(text: str) -> str:
    """``text`` with line breaks and other unprintable characters escaped, so that an error message that
    quotes user input (a quoted key, an agent name, a path) stays on one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def read_text(path: str | Path, what: str) -> str:
    """The UTF-8 text of the file at ``path`` (``what`` it is, for errors), at most :data:`MAX_TEXT_BYTES`
    bytes, line endings normalised as :meth:`Path.read_text` does. Errors name the file."""
    try:
        with Path(path).open("rb") as handle:
            raw = handle.read(MAX_TEXT_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if len(raw) > MAX_TEXT_BYTES:
        raise ScenarioError(f"{path}: {what} is larger than the limit of {MAX_TEXT_BYTES} bytes (1 MiB)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: cannot read {what}: not UTF-8 text") from None
    return text.replace("\r\n", "\n").replace("\r", "\n")


def check_text(text: str, source: str) -> None:
    """Refuse TOML text longer than :data:`MAX_TEXT_BYTES` characters, or with brackets or braces (outside
    strings and comments) nested deeper than :data:`MAX_NESTING`: cheap, and before any parsing."""
    if len(text) > MAX_TEXT_BYTES:
        raise ScenarioError(
            f"{source}: {len(text)} characters, more than the limit of {MAX_TEXT_BYTES} (1 MiB)"
        )
    depth = 0
    for m in _TOKEN.finditer(text):
        c = m.group()
        if c in ("[", "{"):
            depth += 1
            if depth > MAX_NESTING:
                line = text.count("\n", 0, m.start()) + 1
                raise ScenarioError(
                    f"{source}: line {line}: arrays and inline tables nested more than {MAX_NESTING} "
                    "levels deep"
                )
        elif c in ("]", "}"):
            depth = max(0, depth - 1)


def nesting(data: object) -> int:
    """How many dicts and lists are nested inside one another in ``data``, the outermost counted; walked
    without recursion, and only until past :data:`MAX_NESTING` + 1."""
    deepest = 0
    stack: list[tuple[object, int]] = [(data, 0)]
    while stack:
        value, depth = stack.pop()
        children: Any
        if isinstance(value, dict):
            children = value.values()
        elif isinstance(value, list | tuple):
            children = value
        else:
            continue
        depth += 1
        deepest = max(deepest, depth)
        if deepest > MAX_NESTING + 1:
            break
        stack.extend((child, depth) for child in children)
    return deepest


def check_nesting(data: object, source: str, document: bool = True) -> None:
    """Refuse parsed data nested deeper than :data:`MAX_NESTING` (a ``document``'s own table not counted):
    tables made by dotted keys or headers, and ``--set`` paths, nest without brackets."""
    if nesting(data) > MAX_NESTING + document:
        raise ScenarioError(f"{source}: tables and arrays nested more than {MAX_NESTING} levels deep")


def parse_document(text: str, source: str) -> dict[str, Any]:
    """Parse a whole TOML document within the limits above; every failure is a one-line
    :class:`~fcswarm.errors.ScenarioError` naming ``source``."""
    check_text(text, source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {one_line(str(exc))}") from None
    except RecursionError:  # check_text refuses such nesting first; this is the backstop
        raise ScenarioError(f"{source}: not valid TOML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ScenarioError(f"{source}: not valid TOML: {one_line(str(exc))}") from None
    check_nesting(data, source)
    return data


def parse_value(text: str) -> Any:
    """Parse one TOML value (``7``, ``0.1``, ``[0, 0, 1]``, ``"x"``, ``true``); a bare word stays a string.
    Text beyond the limits above raises :class:`~fcswarm.errors.ScenarioError` (``value: ...``)."""
    check_text(text, "value")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    except RecursionError:  # check_text refuses such nesting first; this is the backstop
        raise ScenarioError("value: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise ScenarioError(f"value: not a valid TOML value: {one_line(str(exc))}") from None
    check_nesting(value, "value", document=False)
    return value


def dumps(data: dict[str, Any]) -> str:
    """Serialise a plain dict as a TOML document (tomli-w: every key quoted where TOML needs it, strings
    escaped, floats including inf and nan; the output reads back equal with :func:`parse_document`)."""
    import tomli_w

    return tomli_w.dumps(data)
