"""JSON for results files and printed results: NaN and infinities become ``null`` (standard JSON, which
``json.dumps`` does not write by default), numpy and torch scalars become numbers.

Examples:
    >>> dumps({"minADE": float("nan"), "n": 3})
    '{"minADE": null, "n": 3}'
"""

from __future__ import annotations

import json
import math
from typing import Any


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
