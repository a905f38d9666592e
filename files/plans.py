"""Reading and writing plan files: JSON by default, msgpack when the name ends in ``.msgpack``.

The document itself is described in docs/formats.md and built by :meth:`chronofleet.shared.plan.Plan.to_dict`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack

from chronofleet.shared.plan import Plan


class PlanFileError(ValueError):
    """A plan file that is not JSON or msgpack: bad input, reported in one line by the CLI."""


def is_msgpack(path: Path) -> bool:
    return path.suffix.lower() in (".msgpack", ".mpk")


def write_plan(plan: Plan, path: str | Path) -> Path:
    """Write ``plan`` to ``path`` (creating its folder) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = plan.to_dict()
    if is_msgpack(path):
        path.write_bytes(msgpack.packb(doc, use_bin_type=True))
    else:
        path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def read_plan_document(path: str | Path) -> Any:
    """The decoded plan document, unchecked (the audit checks it; :meth:`Plan.from_dict` too)."""
    path = Path(path)
    data = path.read_bytes()
    if is_msgpack(path):
        try:
            return msgpack.unpackb(data, raw=False)
        except (msgpack.UnpackException, ValueError) as exc:
            raise PlanFileError(f"{path}: not a msgpack plan ({exc})") from None
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlanFileError(f"{path}: not a JSON plan ({exc})") from None
