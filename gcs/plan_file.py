"""Reading and writing plan files (``stl-fleet-plan/1`` JSON) at the edge.

Writes are atomic (a temporary file in the same folder, then a rename), so
an interrupted ``gcs plan`` never leaves a half-written plan behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from planning.errors import PlanFormatError
from planning.plan import Plan, plan_from_document, plan_to_document


def read_plan(path: str | os.PathLike[str]) -> Plan:
    """Load a plan file; every failure is a :class:`PlanFormatError` naming the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise PlanFormatError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanFormatError(f"{p}: not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    try:
        return plan_from_document(doc)
    except PlanFormatError as exc:
        raise PlanFormatError(f"{p}: {exc}") from None


def write_json_atomic(doc: object, path: str | os.PathLike[str]) -> Path:
    """Write ``doc`` as JSON to ``path`` atomically; returns the path written."""
    p = Path(path)
    if p.exists() and not p.is_file() and not p.is_dir():
        # A device or FIFO (``-o /dev/stdout``): write through it; renaming
        # over it would destroy the device node.
        with open(p, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, allow_nan=False)
            fh.write("\n")
        return p
    if p.is_symlink():
        p = p.resolve()  # replace the file the link points to, never the link itself
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(20, "Not a directory", str(parent))
            break
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        # mkstemp creates 0600; a plan is an ordinary file (mode from the umask).
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, allow_nan=False)
            fh.write("\n")
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def check_writable(path: str | os.PathLike[str]) -> None:
    """Raise the :class:`OSError` that :func:`write_json_atomic` would raise for ``path``.

    Lets a command refuse an unwritable output before minutes of work.
    """
    p = Path(path)
    if p.exists() and not p.is_file():
        if p.is_dir():
            raise IsADirectoryError(21, "Is a directory", str(p))
        return  # a device or FIFO: written through
    write_json_atomic({}, p.with_name(f".{p.name}.probe"))
    os.unlink(p.with_name(f".{p.name}.probe"))


def write_plan(plan: Plan, path: str | os.PathLike[str]) -> Path:
    """Write ``plan`` to ``path`` (atomic); returns the path written."""
    return write_json_atomic(plan_to_document(plan), path)
