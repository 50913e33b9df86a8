"""The pair store's write-ahead log: one checksummed binary record per micro-batch, in segment files
``wal.<seq>.log`` (see server/store.py for how records are appended, folded and replayed).

A record: header (magic ``QWL2``, crc32 of the rest of the header, crc32 of the payload, payload bytes,
first row, rows, obs dim, action dim, trajectory code of the first new id, number of new ids), then the
new trajectory ids (u32 length + utf-8 each), then the raw bytes of the columns ``COLUMNS`` in that order.

The header's own checksum tells a torn last record (a whole header, its payload cut short by a crash:
never acknowledged, dropped) from a damaged one (a flipped bit in the payload size made an acknowledged
record look torn, and it was dropped with a "torn" warning). Records of the first format (magic ``QWAL``,
one crc32 over header and payload), left by a crash of an older QoQ, are still replayed; a last one that runs
past the file's end is torn only when its size fits its rows and dims.
"""
from __future__ import annotations

import logging
import struct
import zlib
from pathlib import Path

import numpy as np

from qoq.indexer.errors import CorruptArtefact

COLUMNS = ("ids", "maxes", "obs", "action", "vector")
WAL_MAGIC, WAL_MAGIC_V1 = b"QWL2", b"QWAL"
_HDR = struct.Struct("<4sIIIQIIIII")  # magic, header crc, payload crc, size, lo, b, d, a, code0, nids
_HDR_V1 = struct.Struct("<4sIIQIIIII")  # magic, crc, size, lo, b, d, a, code0, nids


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
    tail = _HDR.pack(WAL_MAGIC, 0, zlib.crc32(payload), len(payload), lo, b, d, a, code0, len(new_ids))[8:]
    return b"".join((WAL_MAGIC, struct.pack("<I", zlib.crc32(tail)), tail, payload))


def _header(data: bytes, pos: int, path: Path, last: bool, dim: int) -> tuple[int, int, tuple[int, ...]] | None:
    """The record at ``pos``: ``(payload start, payload end, (lo, b, d, a, code0, nids))``; None for a torn
    last record (dropped); CorruptArtefact for any other damage."""
    n = len(data)

    def torn() -> None:
        if not last:
            raise CorruptArtefact(f"{path}: truncated write-ahead log record at byte {pos}")
        logging.getLogger(__name__).warning("%s: dropped a torn last record (bytes %d..%d, a write a crash cut "
                                            "short; never acknowledged)", path, pos, n)

    magic = data[pos:pos + 4]
    hdr = _HDR if magic == WAL_MAGIC else _HDR_V1 if magic == WAL_MAGIC_V1 else None
    if hdr is None and n - pos < _HDR.size:  # (shorter than a header, whatever its bytes: a kill's prefix,
        return torn()                            #  or the zeros a power cut can leave past a file's last write)
    if hdr is None:
        raise CorruptArtefact(f"{path}: bad write-ahead log record at byte {pos}")
    if n - pos < hdr.size:
        return torn()
    if hdr is _HDR:
        _, hcrc, pcrc, size, *fields = hdr.unpack_from(data, pos)
        if zlib.crc32(data[pos + 8:pos + hdr.size]) != hcrc:
            raise CorruptArtefact(f"{path}: write-ahead log record at byte {pos} fails its header checksum")
    else:
        _, crc, size, *fields = hdr.unpack_from(data, pos)
    start = pos + hdr.size
    end = start + size
    if end > n:
        if hdr is _HDR_V1 and not _v1_size_fits(data, start, size, fields, dim):  # (no header checksum there)
            raise CorruptArtefact(f"{path}: write-ahead log record at byte {pos} has a damaged header (its size "
                                  f"{size} does not fit its {fields[1]} rows)")
        return torn()
    payload = data[start:end]
    ok = (zlib.crc32(payload) == pcrc if hdr is _HDR
          else zlib.crc32(payload, zlib.crc32(data[pos + 8:start])) == crc)
    if not ok:
        raise CorruptArtefact(f"{path}: write-ahead log record at byte {pos} fails its checksum")
    return start, end, tuple(fields)


def _v1_size_fits(data: bytes, start: int, size: int, fields: list[int], dim: int) -> bool:
    """Whether a first-format record's payload size agrees with its rows and dims (the new trajectory ids' bytes
    read where the data holds them): a flipped size bit, not a torn write, when it does not."""
    _, b, d, a, _, nids = fields
    fixed = b * (2 * 8 + 2 * 8 + 4 * d + 4 * a + 4 * dim)
    q, n = start, len(data)
    for _ in range(nids):
        if q + 4 > n:  # (the ids are cut off too: all that can be said is a lower bound)
            return size >= fixed + 4 * nids
        (ln,) = struct.unpack_from("<I", data, q)
        q += 4 + ln
    return size == fixed + (q - start)


def decode_records(data: bytes, path: Path, dim: int, last: bool = True):
    """Yield ``(lo, rows, code0, new_ids)`` per record of a log segment. A torn final record (of the
    newest segment) is dropped -- it was never acknowledged; any other damage is CorruptArtefact."""
    pos, n = 0, len(data)
    while pos < n:
        rec = _header(data, pos, path, last, dim)
        if rec is None:
            return
        start, end, (lo, b, d, a, code0, nids) = rec
        payload, size = data[start:end], end - start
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
