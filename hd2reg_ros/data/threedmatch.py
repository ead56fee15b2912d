"""3DMatch ``gt.log`` files: fragment-pair ground truth.

Each entry is a header line ``i j n`` (fragment ids and the scene's fragment count) followed by four rows of a
4x4 matrix ``T`` that maps fragment j's points into fragment i's frame: ``x_i = T @ x_j``, i.e. ``T_i_j``
(``T_target_source`` with target i, source j).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class GtLogEntry:
    """One gt.log record: fragments ``i`` (target) and ``j`` (source) of ``n``; ``T`` (4, 4) float64 = T_i_j."""

    i: int
    j: int
    n: int
    T: np.ndarray


def read_gt_log(path: str | Path) -> list[GtLogEntry]:
    """Parse a 3DMatch gt.log (whitespace separated, blank lines ignored) into entries in file order."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"gt.log file {path} does not exist")
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % 5:
        raise ValueError(f"{path}: {len(lines)} non-empty lines is not a multiple of 5 (header + 4 matrix rows)")
    entries = []
    for k in range(0, len(lines), 5):
        header, rows = lines[k], lines[k + 1 : k + 5]
        if len(header) != 3 or any(len(row) != 4 for row in rows):
            raise ValueError(f"{path}: malformed entry at non-empty line {k + 1}: expected 'i j n' then 4x4 rows")
        try:
            i, j, n = (int(v) for v in header)
            T = np.array([[float(v) for v in row] for row in rows], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{path}: malformed numbers in entry at non-empty line {k + 1}: {exc}") from exc
        entries.append(GtLogEntry(i=i, j=j, n=n, T=T))
    return entries


def write_gt_log(path: str | Path, entries: Iterable[GtLogEntry]) -> Path:
    """Write entries in gt.log layout; floats use the shortest repr that reads back bit-exactly."""
    path = Path(path)
    out = []
    for entry in entries:
        T = np.asarray(entry.T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"entry ({entry.i}, {entry.j}) has T of shape {T.shape}, expected (4, 4)")
        out.append(f"{int(entry.i)}\t{int(entry.j)}\t{int(entry.n)}")
        out.extend("\t".join(repr(float(v)) for v in row) for row in T)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out) + ("\n" if out else ""))
    return path
