"""Strict JSON (RFC 8259) for everything the project writes: no NaN/Infinity tokens, which Python's ``json`` emits
by default and strict parsers (jq, JavaScript, Go) reject. Non-finite numbers become null."""

from __future__ import annotations

import json
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf, numpy scalars included) replaced by None, numpy scalars
    and arrays turned into Python numbers and lists, tuples into lists: what strict JSON can hold."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def dumps_strict(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`json_safe` (value) with ``allow_nan=False``."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)
