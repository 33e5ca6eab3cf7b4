"""On-disk store of per-sample results, one Parquet file per chunk (pyarrow), written atomically.

A chunk is a dict of equal-length 1-D (or 2-D: stored as fixed-size list columns) NumPy arrays
keyed by column name, covering global sample indices [start, stop). A run directory holds
``chunk_<start>_<stop>.parquet`` files and a ``manifest.json`` naming the run's hash; a resumed
run reuses every chunk already written for the same hash, whatever chunk size wrote it.

Each chunk carries a header, ``chunk_<start>_<stop>.parquet.meta`` (:mod:`qftjax.integrity`:
sha256 and size of the Parquet bytes, the qftjax version, the run hash, the record format),
written before the chunk. A chunk that fails its check (corrupt, truncated, no header, another
version or run) is reported in one warning line, moved aside to ``*.invalid`` and counted as
missing, so it is recomputed and never read.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from qftjax import integrity
from qftjax.errors import QFTInputError
from qftjax.testhooks import pause_after_checkpoint

_NAME = re.compile(r"chunk_(\d{9})_(\d{9})\.parquet$")


def _pa():
    from qftjax.optional import import_optional
    feature = "the Monte Carlo chunk store (Parquet)"
    return import_optional("pyarrow", feature), import_optional("pyarrow.parquet", feature)


class ChunkStore:
    """Chunks of one run under ``root``; ``run_hash`` guards against mixing runs."""

    def __init__(self, root, run_hash: str):
        self.root = Path(root)
        self.run_hash = run_hash
        self.root.mkdir(parents=True, exist_ok=True)
        self._checked: dict[str, tuple] = {}     # chunk name -> (size, mtime) of a file verified here
        man = self.root / "manifest.json"
        old = None
        if man.exists():
            try:
                old = json.loads(man.read_text()).get("run_hash")
            except (OSError, ValueError, AttributeError):   # each chunk still names its run
                integrity.log.warning("warning: chunk store manifest %s is unreadable: rewritten "
                                      "(every chunk is still checked against run %s)", man, run_hash)
                man.unlink()
        if man.exists():
            if old != run_hash:
                raise QFTInputError("store", str(self.root),
                                    f"a directory of the same run (it holds run {old!r}, this is "
                                    f"{run_hash!r}); choose another --out or delete it")
        else:
            _atomic_write_text(man, json.dumps({"run_hash": run_hash}))

    def chunks(self) -> list[tuple[int, int]]:
        """(start, stop) of every complete chunk on disk that passes its check, sorted (one that
        fails is reported and moved aside, see the module docstring)."""
        out = []
        for p in sorted(self.root.iterdir()):
            m = _NAME.match(p.name)
            if m and self._valid(p):
                out.append((int(m.group(1)), int(m.group(2))))
        return sorted(out)

    def _stat(self, path: Path):
        s = path.stat()
        return s.st_size, s.st_mtime_ns

    def _valid(self, path: Path) -> bool:
        if self._checked.get(path.name) == self._stat(path):
            return True
        try:
            self._payload(path)
        except integrity.InvalidRecord as err:
            integrity.discard(err, "chunk", "recomputing it")
            return False
        return True

    def _payload(self, path: Path) -> bytes:
        """The chunk's verified Parquet bytes (raises :class:`qftjax.integrity.InvalidRecord`)."""
        st = self._stat(path)
        data = integrity.read_record(path, kind="chunk", config_hash=self.run_hash, sidecar=True)
        self._checked[path.name] = st
        return data

    def missing(self, n: int, chunk_size: int) -> list[tuple[int, int]]:
        """Ranges of [0, n) not yet covered, cut into pieces of at most ``chunk_size``."""
        covered = np.zeros(n, bool)
        for a, b in self.chunks():
            covered[a:min(b, n)] = True
        out, i = [], 0
        while i < n:
            if covered[i]:
                i += 1
                continue
            j = i
            while j < n and not covered[j] and j - i < chunk_size:
                j += 1
            out.append((i, j))
            i = j
        return out

    def write(self, start: int, stop: int, columns: dict) -> Path:
        pa, pq = _pa()
        arrays, names = [], []
        for k, v in columns.items():
            a = np.asarray(v)
            if a.shape[0] != stop - start:
                raise ValueError(f"column {k}: {a.shape[0]} rows for chunk [{start}, {stop})")
            if a.ndim == 1:
                arrays.append(pa.array(a))
            else:
                flat = pa.array(a.reshape(a.shape[0], -1).ravel())
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, int(np.prod(a.shape[1:]))))
            names.append(k)
        table = pa.Table.from_arrays(arrays, names=names)
        path = self.root / f"chunk_{start:09d}_{stop:09d}.parquet"
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        integrity.write_record(path, sink.getvalue().to_pybytes(), kind="chunk", config_hash=self.run_hash,
                               sidecar=True)
        self._checked[path.name] = self._stat(path)
        pause_after_checkpoint("chunk")
        return path

    def _load(self, a: int, b: int, columns=None) -> dict | None:
        """The columns (all, or those named) of chunk [a, b), verified on the bytes they are parsed
        from; None (reported, moved aside) when the chunk fails its check."""
        pa, pq = _pa()
        path = self.root / f"chunk_{a:09d}_{b:09d}.parquet"
        try:
            data = self._payload(path)
        except integrity.InvalidRecord as err:
            integrity.discard(err, "chunk", "recomputing it")
            return None
        t = pq.read_table(pa.BufferReader(data), columns=None if columns is None else list(columns))
        cols = {}
        for name in t.column_names:
            col = t.column(name).combine_chunks()
            if pa.types.is_fixed_size_list(col.type):
                cols[name] = col.values.to_numpy(zero_copy_only=False).reshape(len(col), -1)
            else:
                cols[name] = col.to_numpy(zero_copy_only=False)
        return cols

    def read(self, n: int | None = None) -> dict:
        """Every valid chunk concatenated in sample order (rows [0, n) when n is given; a chunk
        found invalid here is reported, moved aside and missing, so ``n`` rows raise
        :class:`IncompleteStore`). Each chunk is verified on the bytes it is parsed from. Holds
        every sample in memory: :meth:`iter_chunks` reads one chunk at a time."""
        parts = []
        for a, b in self.chunks():
            cols = self._load(a, b)
            if cols is not None:
                parts.append((a, b, cols))
        if not parts:
            if n:
                raise IncompleteStore(f"store {self.root} does not cover samples 0..{n - 1}")
            return {}
        idx = np.concatenate([np.arange(a, b) for a, b, _ in parts])
        order = np.argsort(idx, kind="stable")
        if n is not None:
            if not np.array_equal(idx[order][:n], np.arange(n)):
                raise IncompleteStore(f"store {self.root} does not cover samples 0..{n - 1}")
            order = order[:n]
        return {k: np.concatenate([c[k] for _, _, c in parts])[order] for k in parts[0][2]}

    def iter_chunks(self, n: int | None = None, columns=None):
        """``(start, stop, columns)`` of each valid chunk in sample order, one chunk in memory at a
        time (the streaming form of :meth:`read`: the same rows, cut at the chunks). With ``n``,
        rows [0, n) exactly: a gap (a chunk missing, or found invalid here: reported and moved
        aside) raises :class:`IncompleteStore` when the iteration reaches it, rows at or past ``n``
        are dropped. ``columns``: read only these (default: every column)."""
        covered = 0
        for a, b in self.chunks():
            if n is not None and a >= n:
                break
            if n is not None and a > covered:
                raise IncompleteStore(f"store {self.root} does not cover samples {covered}..{a - 1}")
            cols = self._load(a, b, columns)
            if cols is None:
                if n is not None:
                    raise IncompleteStore(f"store {self.root} does not cover samples {a}..{b - 1}")
                continue
            lo, hi = max(a, covered) - a, (b if n is None else min(b, n)) - a
            if lo >= hi:
                continue
            if (lo, hi) != (0, b - a):
                cols = {k: v[lo:hi] for k, v in cols.items()}
            covered = a + hi
            yield a + lo, a + hi, cols
        if n is not None and covered < n:
            raise IncompleteStore(f"store {self.root} does not cover samples {covered}..{n - 1}")


class IncompleteStore(ValueError):
    """The store does not cover the samples asked for (e.g. a chunk failed its check on reading)."""


def _atomic_write_text(path: Path, text: str) -> None:
    integrity.atomic_write_bytes(path, text.encode())
