"""Keep generated figures in the README true: blocks between markers are rewritten by the
commands that measure them (``starnetd report``, ``starnetd bench --write``)."""

from __future__ import annotations

from pathlib import Path


def replace_block(path: Path, name: str, body: str) -> bool:
    """Replace the text between ``<!-- BEGIN name -->`` and ``<!-- END name -->`` in ``path``.

    Returns False (and leaves the file alone) when the file or its markers are missing.
    """
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    if not path.exists():
        return False
    text = path.read_text()
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        return False
    path.write_text(text[: i + len(begin)] + "\n" + body.strip("\n") + "\n" + text[j:])
    return True
