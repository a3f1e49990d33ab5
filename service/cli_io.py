"""The command line's files: JSON objects read with a clear message for anything else, and output paths checked
before the work that fills them (so that a typo in ``--out`` loses no plan), then written with a clear message.

Every failure is reported on stderr as ``kinopt: ...`` and is the caller's exit code 2 (bad input), never a
traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

# What matplotlib's savefig writes, by suffix (``service.plot``): checked before planning.
PICTURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp")


def say(message: str) -> None:
    sys.stderr.write(f"kinopt: {message}\n")


def load_object(path: str, what: str = "request") -> dict[str, Any]:
    """The JSON object in ``path``; ``ValueError`` saying why when the file cannot be read, is not UTF-8 JSON,
    or holds something else than an object (a list, a string)."""
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: the {what} must be a JSON object, not a {type(raw).__name__}")
    return raw


def read_object(path: str, what: str = "request") -> dict[str, Any] | None:
    """:func:`load_object`, or None after saying why."""
    try:
        return load_object(path, what)
    except ValueError as exc:
        say(str(exc))
        return None


def writable(path: str | None, flag: str, suffixes: tuple[str, ...] | None = None) -> bool:
    """Whether ``path`` (the value of ``flag``; None: not asked for) can be written: a known suffix when
    ``suffixes`` are given, an existing writable folder, not a folder itself. Says why not."""
    if path is None:
        return True
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        say(f"{flag} {path}: give one of {', '.join(suffixes)}")
        return False
    folder = p.parent
    if not folder.is_dir():
        say(f"{flag} {path}: the folder {folder} does not exist")
        return False
    if p.is_dir():
        say(f"{flag} {path}: is a folder")
        return False
    existed = p.exists()
    try:  # the system's own answer (permissions alone do not tell, e.g. under /proc or a read-only mount)
        with open(p, "a", encoding="utf-8"):
            pass
    except OSError as exc:
        say(f"{flag} {path}: not writable: {exc.strerror or exc}")
        return False
    if not existed:
        p.unlink(missing_ok=True)
    return True


def write_text(path: str, text: str, flag: str) -> bool:
    """Write ``text`` to ``path``; False, after saying why, when the system refuses it."""
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        say(f"{flag} {path}: cannot write: {exc}")
        return False
    return True
