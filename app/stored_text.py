"""Text a client sends, checked once at the edge: what both database engines (SQLite, PostgreSQL)
can store and every answer can send back unchanged.

A lone surrogate (JSON `"\\ud800"`) cannot be encoded as UTF-8, so no answer that echoes it could
be sent; NUL cannot be stored in PostgreSQL's text or jsonb; a non-finite number (`NaN`,
`Infinity`, `1e400`) is not JSON and jsonb refuses it. Each is a 422 naming the field before
anything is written. Multipart text (field values, names, file names) must be UTF-8: Starlette
would read other bytes as Latin-1 and store mojibake, so `StrictMultiPartParser` refuses them.
"""

from __future__ import annotations

import math
from typing import Any

import starlette.requests
from starlette.formparsers import MultiPartException, MultiPartParser, parse_options_header

# Nesting of free JSON (`metadata`): deeper is refused (a 1 MB body could nest 500,000 deep).
MAX_JSON_DEPTH = 32


def printable(text: str) -> str:
    """`text` with whatever UTF-8 cannot encode written as a backslash escape (for messages)."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def text_problem(text: str) -> str | None:
    """Why `text` cannot be stored and sent back faithfully, or None."""
    if "\x00" in text:
        return "holds NUL (U+0000), which cannot be stored"
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as error:
        return f"holds a lone surrogate (U+{ord(text[error.start]):04X}), which is not Unicode text"
    return None


def json_problem(value: Any, path: str, depth: int = 0) -> str | None:
    """The first member of free JSON `value` (at `path`, e.g. `metadata`) that cannot be stored,
    with the path to it (`metadata.a[2]`), or None."""
    if depth > MAX_JSON_DEPTH:
        return f"{path}: nested deeper than {MAX_JSON_DEPTH} levels"
    if isinstance(value, str):
        why = text_problem(value)
        return None if why is None else f"{path}: the text {why}"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{path}: {value} is not a JSON number"
    if isinstance(value, dict):
        for key, member in value.items():
            why = text_problem(key)
            if why is not None:
                return f"{path}: the key {printable(ascii(key))} {why}"
            found = json_problem(member, f"{path}.{printable(key)}", depth + 1)
            if found is not None:
                return found
    if isinstance(value, list):
        for index, member in enumerate(value):
            found = json_problem(member, f"{path}[{index}]", depth + 1)
            if found is not None:
                return found
    return None


def _utf8(raw: bytes | bytearray, what: str, *, nul: bool = False) -> None:
    """MultiPartException unless `raw` is UTF-8 (and, unless `nul`, free of NUL)."""
    try:
        text = bytes(raw).decode("utf-8")
    except UnicodeDecodeError:
        raise MultiPartException(f"{what} is not valid UTF-8") from None
    if not nul and "\x00" in text:
        raise MultiPartException(f"{what} holds NUL (U+0000), which cannot be stored")


class StrictMultiPartParser(MultiPartParser):
    """Starlette's multipart parser, refusing text parts, part names and file names that are not
    UTF-8 (it would decode them as Latin-1), and file names holding NUL: a 422 naming the field
    (NUL in a text field is the field's own pattern error)."""

    def on_headers_finished(self) -> None:
        _, options = parse_options_header(self._current_part.content_disposition)
        if b"name" in options:  # names are looked up, never stored: NUL in one is just no field of ours
            _utf8(options[b"name"], "a form field name", nul=True)
        if b"filename" in options:
            _utf8(options[b"filename"], "the file name of form field " + printable(repr(
                bytes(options.get(b"name", b"")).decode("utf-8", "backslashreplace"))))
        super().on_headers_finished()

    def on_part_end(self) -> None:
        if self._current_part.file is None:
            _utf8(self._current_part.data, f"form field {self._current_part.field_name!r}", nul=True)
        super().on_part_end()


def install_strict_forms() -> None:
    """Every `Request.form()` parses multipart bodies with `StrictMultiPartParser`."""
    starlette.requests.MultiPartParser = StrictMultiPartParser  # type: ignore[misc]
