"""JSON for results files and printed results: NaN and infinities become ``null`` (standard JSON, which
``json.dumps`` does not write by default), numpy and torch scalars become numbers.

Examples:
    >>> dumps({"minADE": float("nan"), "n": 3})
    '{"minADE": null, "n": 3}'
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

MAX_DEPTH = 64  # nesting levels a card or config file may have (ours have a few)


def json_safe(x: Any) -> Any:
    """``x`` with non-finite floats replaced by None, containers recursed, scalars with ``.item()`` unboxed."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if hasattr(x, "item") and callable(x.item) and getattr(x, "ndim", 1) == 0:
        return json_safe(x.item())
    return x


def dumps(x: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`json_safe` ``(x)``; raises on anything still not JSON (``allow_nan=False``)."""
    kwargs.setdefault("default", str)
    return json.dumps(json_safe(x), allow_nan=False, **kwargs)


def read_json(path: str | Path, error: type[Exception] = ValueError, max_depth: int = MAX_DEPTH) -> Any:
    """A JSON file's value; ``error`` naming the file when it is unreadable, not JSON (or not UTF-8), or
    nested deeper than ``max_depth`` (a RecursionError would name no file).

    Examples:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "deep.json"
        >>> _ = f.write_text("[" * 5000 + "]" * 5000)
        >>> read_json(f)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: ...deep.json: nested deeper than 64 levels
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text ({e})") from None
    depth = level = 0
    in_str = esc = False
    for ch in text:  # the nesting depth, before the parser recurses into it
        if in_str:
            esc, in_str = (False, in_str) if esc else (ch == "\\", ch != '"')
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            level += 1
            depth = max(depth, level)
            if depth > max_depth:
                raise error(f"{path}: nested deeper than {max_depth} levels")
        elif ch in "]}":
            level -= 1
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise error(f"{path}: not valid JSON ({e})") from None
