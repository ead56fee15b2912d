"""Another dataset's samples made once (validation pairs), kept in memory or as ``pair_<index>.npz`` files."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from .pair_sample import PairSample, check_index


class PrecomputedPairs(Dataset):
    """Another dataset's samples made once: validation pairs, kept in memory or as ``pair_<index>.npz`` files.

    Item k is ``dataset[indices[k]]`` (default: every index). A sample is computed on the first request for it and
    then kept in this process's memory; with ``cache_dir`` it is also written atomically to a file named by the
    wrapped dataset's index, and later requests in any process or run load that file. A cache folder belongs to
    one dataset configuration: pass a ``fingerprint`` (any string describing it) to have a mismatching folder
    rejected. ``set_epoch`` is not forwarded: the cached augmentation is whatever the wrapped dataset's epoch was
    when a sample was made (validation sets normally have none).

    Args:
        dataset: any dataset returning :class:`PairSample`.
        cache_dir: folder of the .npz files (created), or None for memory only.
        fingerprint: optional configuration id stored in ``cache_dir/fingerprint.txt``.
        indices: the wrapped dataset's indices to expose (e.g. a spread-out validation subset).
    """

    def __init__(self, dataset: Dataset, cache_dir: str | Path | None = None, fingerprint: str | None = None,
                 indices: Sequence[int] | None = None) -> None:
        self.dataset = dataset
        n = len(dataset)  # type: ignore[arg-type]
        self.indices = list(range(n)) if indices is None else [check_index(i, n) for i in indices]
        self._memory: dict[int, PairSample] = {}
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        if self.cache_dir is None:
            return
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        if fingerprint is not None:
            stamp = self.cache_dir / "fingerprint.txt"
            if stamp.is_file():
                if stamp.read_text(encoding="utf-8") != fingerprint:
                    raise ValueError(f"{self.cache_dir} holds pairs of another configuration "
                                     f"({stamp.read_text(encoding='utf-8')!r} != {fingerprint!r})")
            else:
                stamp.write_text(fingerprint, encoding="utf-8")

    def __len__(self) -> int:
        return len(self.indices)

    def path(self, index: int) -> Path | None:
        """The cache file of item ``index`` (None without ``cache_dir``)."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"pair_{self.indices[check_index(index, len(self))]:07d}.npz"

    def __getitem__(self, index: int) -> PairSample:
        index = check_index(index, len(self))
        if index in self._memory:
            return self._memory[index]
        path = self.path(index)
        if path is not None and path.is_file():
            sample = _load_sample(path)
        else:
            sample = self.dataset[self.indices[index]]
            if path is not None:
                tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # atomic: workers may race
                np.savez(tmp, src=sample.src, tgt=sample.tgt, T_tgt_src=sample.T_tgt_src,
                         src_input=sample.src_input, tgt_input=sample.tgt_input,
                         meta=np.array(json.dumps(sample.meta, sort_keys=True)))
                os.replace(tmp, path)
                sample = _load_sample(path)  # so the first and every later call return the same (JSON-typed) meta
        self._memory[index] = sample
        return sample

    def precompute(self) -> None:
        """Make every item now (and its file, with ``cache_dir``)."""
        for index in range(len(self)):
            self[index]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_memory": {}}  # workers re-read files instead of receiving every sample


def _load_sample(path: Path) -> PairSample:
    with np.load(path, allow_pickle=False) as data:
        return PairSample(src=data["src"], tgt=data["tgt"], T_tgt_src=data["T_tgt_src"],
                          src_input=data["src_input"], tgt_input=data["tgt_input"],
                          meta=json.loads(str(data["meta"])))
