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
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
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


def write_plan(plan: Plan, path: str | os.PathLike[str]) -> Path:
    """Write ``plan`` to ``path`` (atomic); returns the path written."""
    return write_json_atomic(plan_to_document(plan), path)
