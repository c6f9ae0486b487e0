"""Keep generated figures in the README true: blocks between markers are rewritten by the
commands that measure them (``starnetd report``, ``starnetd bench --write``)."""

from __future__ import annotations

from pathlib import Path


def _markers(name: str) -> tuple[str, str]:
    return f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"


def _block_span(path: Path, name: str) -> tuple[str, int, int] | None:
    """(the file's text, where the block's BEGIN marker and its END marker start), or None
    when the file or its markers are missing."""
    if not path.exists():
        return None
    begin, end = _markers(name)
    text = path.read_text()
    i, j = text.find(begin), text.find(end)
    return None if i < 0 or j < i else (text, i, j)


def has_block(path: Path, name: str) -> bool:
    """Whether ``path`` holds the block ``name`` (both its markers, in order)."""
    return _block_span(path, name) is not None


def replace_block(path: Path, name: str, body: str) -> bool:
    """Replace the text between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` in ``path``.

    Returns False (and leaves the file alone) when the file or its markers are missing.
    """
    span = _block_span(path, name)
    if span is None:
        return False
    text, i, j = span
    begin = _markers(name)[0]
    path.write_text(text[: i + len(begin)] + "\n" + body.strip("\n") + "\n" + text[j:])
    return True
