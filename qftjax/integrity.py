"""Stored records that are checked before they are read: checkpoints and sample chunks.

A record is a payload (bytes) plus a header naming the payload's sha256 and size, the qftjax
version that wrote it, the hash of the configuration that produced it, its kind (``chunk``,
``tuner``, ``joint``, ``sweep``, ...) and the record format. Two layouts:

- *sealed* (default, one file): ``QFTJAX-RECORD 1\\n`` + the header as one JSON line + ``\\n`` +
  the payload. For a checkpoint overwritten in place: one ``os.replace`` swaps old for new.
- *sidecar* (``sidecar=True``): the payload file stays as it is (a Parquet chunk readable by any
  tool) and the header is ``<file>.meta`` (JSON). The sidecar is written before the payload, so
  a payload on disk always has its header; a kill between the two leaves only a header, and no
  record (nothing is listed by its payload's name). Meant for files written once.

Every file goes down atomically (:func:`atomic_write_bytes`: a temporary file in the same
directory, fsynced, then renamed; a write that fails part-way leaves no file behind).
:func:`read_record` verifies everything and raises :class:`InvalidRecord` (with ``code`` and a
readable ``reason``) on the first failure; :func:`discard` reports one (a single warning line on
the ``qftjax.integrity`` logger, naming the file and the reason) and moves it aside to
``<file>.invalid``, so the caller recomputes it and never reads it.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
from pathlib import Path

from qftjax.testhooks import kill_point

FORMAT = 1
MAGIC = b"QFTJAX-RECORD "
SIDECAR_SUFFIX = ".meta"
INVALID_SUFFIX = ".invalid"
log = logging.getLogger("qftjax.integrity")


class InvalidRecord(Exception):
    """A stored record that failed its check. ``code``: one of ``missing-header``, ``unparsable``,
    ``format``, ``kind``, ``truncated``, ``checksum``, ``version``, ``config``."""

    def __init__(self, path, code: str, reason: str):
        self.path, self.code, self.reason = Path(path), code, reason
        super().__init__(f"{self.path}: {reason}")


def package_version() -> str:
    from qftjax import __version__
    return __version__


def config_digest(text: str, n: int = 16) -> str:
    """A short sha256 hex digest of ``text`` (to turn a long key into a config hash)."""
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path``: temporary file in the same directory, fsync, ``os.replace``.
    A reader sees the old file or the new one; a failed write leaves no temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        kill_point("write-tmp", path)          # test hook (qftjax.testhooks): nothing unless set
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):       # the rename itself durable (best effort)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return path


def _header(payload: bytes, kind: str, config_hash: str) -> dict:
    return {"format": FORMAT, "kind": kind, "size": len(payload),
            "sha256": hashlib.sha256(payload).hexdigest(), "version": package_version(),
            "config_hash": config_hash}


def sidecar_path(path) -> Path:
    path = Path(path)
    return path.with_name(path.name + SIDECAR_SUFFIX)


def write_record(path, payload: bytes, *, kind: str, config_hash: str, sidecar: bool = False) -> Path:
    """Store ``payload`` at ``path`` with its header (see the module docstring)."""
    payload = bytes(payload)
    head = _header(payload, kind, config_hash)
    if sidecar:
        atomic_write_bytes(sidecar_path(path), (json.dumps(head, sort_keys=True) + "\n").encode())
        kill_point("sidecar-written", path)
        out = atomic_write_bytes(path, payload)
    else:
        line = json.dumps(head, sort_keys=True).encode()
        out = atomic_write_bytes(path, MAGIC + str(FORMAT).encode() + b"\n" + line + b"\n" + payload)
    kill_point("record-stored", path)
    return out


def _split_sealed(path: Path, blob: bytes) -> tuple[dict, bytes]:
    if not blob.startswith(MAGIC):
        raise InvalidRecord(path, "unparsable", "not a qftjax record (no header: an older format or "
                                                "another file)")
    first = blob.find(b"\n")
    second = blob.find(b"\n", first + 1) if first >= 0 else -1
    if second < 0:
        raise InvalidRecord(path, "truncated", f"truncated inside its header ({len(blob)} bytes)")
    try:
        head = json.loads(blob[first + 1:second])
    except ValueError as exc:
        raise InvalidRecord(path, "unparsable", f"unparsable header ({exc})") from None
    return head, blob[second + 1:]


def read_record(path, *, kind: str, config_hash: str | None, sidecar: bool = False) -> bytes:
    """The verified payload of the record at ``path`` (``config_hash=None``: any config; for
    inspection only). Raises :class:`InvalidRecord`, or FileNotFoundError if ``path`` is absent."""
    path = Path(path)
    blob = path.read_bytes()
    if sidecar:
        meta = sidecar_path(path)
        try:
            head = json.loads(meta.read_text())
        except FileNotFoundError:
            raise InvalidRecord(path, "missing-header", f"its header {meta.name} is missing") from None
        except (OSError, ValueError) as exc:
            raise InvalidRecord(path, "unparsable", f"unparsable header {meta.name} ({exc})") from None
        payload = blob
    else:
        head, payload = _split_sealed(path, blob)
    if not isinstance(head, dict):
        raise InvalidRecord(path, "unparsable", "unparsable header (not a JSON object)")
    if head.get("format") != FORMAT:
        raise InvalidRecord(path, "format", f"record format {head.get('format')!r}, this version reads {FORMAT}")
    if head.get("kind") != kind:
        raise InvalidRecord(path, "kind", f"a {head.get('kind')!r} record where a {kind!r} one was expected")
    size = head.get("size")
    if size != len(payload):
        code = "truncated" if isinstance(size, int) and len(payload) < size else "checksum"
        raise InvalidRecord(path, code, f"{'truncated: ' if code == 'truncated' else 'size mismatch: '}"
                                        f"{len(payload)} bytes of {size}")
    digest = hashlib.sha256(payload).hexdigest()
    if digest != head.get("sha256"):
        raise InvalidRecord(path, "checksum", f"checksum mismatch (sha256 {digest[:12]}..., header says "
                                              f"{str(head.get('sha256'))[:12]}...)")
    if head.get("version") != package_version():
        raise InvalidRecord(path, "version", f"written by qftjax {head.get('version')}, this is "
                                             f"{package_version()}")
    if config_hash is not None and head.get("config_hash") != config_hash:
        raise InvalidRecord(path, "config", f"written for config {head.get('config_hash')!r}, this run "
                                            f"is {config_hash!r}")
    return payload


def discard(err: InvalidRecord, what: str = "record", action: str = "recomputing it") -> Path:
    """Report ``err`` in one warning line and move its file (and sidecar) aside to
    ``<file>.invalid``; returns that path."""
    path = err.path
    aside = path.with_name(path.name + INVALID_SUFFIX)
    with contextlib.suppress(FileNotFoundError):
        os.replace(path, aside)
    meta = sidecar_path(path)
    with contextlib.suppress(FileNotFoundError):
        os.replace(meta, meta.with_name(meta.name + INVALID_SUFFIX))
    log.warning("warning: stored %s %s is invalid (%s): moved to %s, %s", what, path, err.reason,
                aside.name, action)
    return aside


def load_valid(path, *, kind: str, config_hash: str | None, sidecar: bool = False,
               what: str = "checkpoint", action: str = "recomputing it") -> bytes | None:
    """The verified payload at ``path``; None when there is none, or when it was invalid (then
    reported and moved aside by :func:`discard`)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return read_record(path, kind=kind, config_hash=config_hash, sidecar=sidecar)
    except InvalidRecord as err:
        discard(err, what, action)
        return None
