"""The pair store's write-ahead log: one checksummed binary record per micro-batch, in segment files
``wal.<seq>.log`` (see server/store.py for how records are appended, folded and replayed).

A record: header (magic, crc32 of everything after it, payload bytes, first row, rows, obs dim, action
dim, trajectory code of the first new id, number of new ids), then the new trajectory ids (u32 length
+ utf-8 each), then the raw bytes of the columns ``COLUMNS`` in that order.
"""
from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import numpy as np

from qoq.indexer.errors import CorruptArtefact

COLUMNS = ("ids", "maxes", "obs", "action", "vector")
WAL_MAGIC = b"QWAL"
_HDR = struct.Struct("<4sIIQIIIII")


def segments(directory: Path) -> list[tuple[int, Path]]:
    """The log segments in ``directory``, oldest first, as ``(seq, path)``."""
    out = []
    for p in directory.glob("wal.*.log"):
        try:
            out.append((int(p.name.split(".")[1]), p))
        except ValueError:
            continue
    return sorted(out)


def encode_record(lo: int, rows: dict[str, np.ndarray], code0: int, new_ids: list[str]) -> bytes:
    """One log record: header, new trajectory ids (u32 length + utf-8 each), the columns' bytes."""
    b, d, a = len(rows["ids"]), rows["obs"].shape[1], rows["action"].shape[1]
    parts = [struct.pack("<I", len(x)) + x for x in (i.encode() for i in new_ids)]
    parts += [rows[k].tobytes() for k in COLUMNS]
    payload = b"".join(parts)
    tail = _HDR.pack(WAL_MAGIC, 0, len(payload), lo, b, d, a, code0, len(new_ids))[8:]
    crc = zlib.crc32(payload, zlib.crc32(tail))
    return b"".join((WAL_MAGIC, struct.pack("<I", crc), tail, payload))


def _torn(path: Path, pos: int, n: int) -> None:
    logging.getLogger(__name__).warning("%s: dropped a torn last record (bytes %d..%d, a write a crash cut short; "
                                        "never acknowledged)", path, pos, n)


def decode_records(data: bytes, path: Path, dim: int, last: bool = True):
    """Yield ``(lo, rows, code0, new_ids)`` per record of a log segment. A torn final record (of the
    newest segment) is dropped -- it was never acknowledged; any other damage is CorruptArtefact."""
    pos, n = 0, len(data)
    while pos < n:
        if n - pos < _HDR.size:
            if last:
                _torn(path, pos, n)
                return
            raise CorruptArtefact(f"{path}: truncated write-ahead log record at byte {pos}")
        magic, crc, size, lo, b, d, a, code0, nids = _HDR.unpack_from(data, pos)
        if magic != WAL_MAGIC:
            raise CorruptArtefact(f"{path}: bad write-ahead log record at byte {pos}")
        end = pos + _HDR.size + size
        if end > n:
            if last:
                _torn(path, pos, n)
                return
            raise CorruptArtefact(f"{path}: truncated write-ahead log record at byte {pos}")
        payload = data[pos + _HDR.size:end]
        if zlib.crc32(payload, zlib.crc32(data[pos + 8:pos + _HDR.size])) != crc:
            raise CorruptArtefact(f"{path}: write-ahead log record at byte {pos} fails its checksum")
        q, ids = 0, []
        try:
            for _ in range(nids):
                (ln,) = struct.unpack_from("<I", payload, q)
                ids.append(payload[q + 4:q + 4 + ln].decode())
                q += 4 + ln
            rows = {}
            for k, (w, dt) in (("ids", (2, np.int64)), ("maxes", (2, np.float64)), ("obs", (d, np.float32)),
                               ("action", (a, np.float32)), ("vector", (dim, np.float32))):
                nb = b * w * np.dtype(dt).itemsize
                rows[k] = np.frombuffer(payload, dt, b * w, q).reshape(b, w).copy()
                q += nb
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            raise CorruptArtefact(f"{path}: malformed write-ahead log record at byte {pos} ({e})") from e
        if q != size:
            raise CorruptArtefact(f"{path}: malformed write-ahead log record at byte {pos}")
        yield lo, rows, code0, ids
        pos = end
