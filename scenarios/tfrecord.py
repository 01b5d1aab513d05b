"""TFRecord framing without TensorFlow: lazy reading and writing of length-prefixed, CRC-checked records.

Per record: ``uint64 length`` (little endian), ``uint32 masked_crc32c(length bytes)``,
``data[length]``, ``uint32 masked_crc32c(data)`` (../shared/womd/SCHEMA.md). Shards may be
gzip-compressed; compression is detected from the file's magic bytes, not its name.
"""

from __future__ import annotations

import glob
import gzip
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import crc32c as _crc32c

_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
MAX_RECORD_BYTES = 1 << 31  # a length beyond this is a corrupt header, not a record


class RecordError(ValueError):
    """A record that cannot be read, with the file and record index it came from.

    ``recoverable`` tells whether reading can go on with the next record of the same file (the
    framing is intact) or the rest of the file is lost (the length itself is unreadable).
    """

    def __init__(self, path: str | os.PathLike[str], index: int | None, reason: str,
                 recoverable: bool = True) -> None:
        self.path = str(path)
        self.index = index
        self.reason = reason
        self.recoverable = recoverable
        where = self.path if index is None else f"{self.path}: record {index}"
        super().__init__(f"{where}: {reason}")


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC-32C of ``data``."""
    crc = _crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def expand_paths(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Files, directories (their ``*.tfrecord*`` files, sorted) and glob patterns -> files.

    Raises:
        RecordError: a path that names nothing, or a directory or pattern without shards.
    """
    files: list[Path] = []
    for raw in paths:
        text = str(raw)
        path = Path(text)
        if path.is_dir():
            found = sorted(p for p in path.iterdir()
                           if p.is_file() and ".tfrecord" in p.name and not p.name.startswith("."))
            if not found:
                raise RecordError(path, None, "directory holds no *.tfrecord* files")
            files += found
        elif path.is_file():
            files.append(path)
        elif glob.has_magic(text):
            found = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file() and not Path(p).name.startswith("."))
            if not found:
                raise RecordError(text, None, "pattern matches no files")
            files += found
        else:
            raise RecordError(path, None, "no such file or directory")
    return files


def _open(path: Path) -> BinaryIO:
    handle = open(path, "rb")  # noqa: SIM115 - closed by the caller's context
    magic = handle.read(2)
    handle.seek(0)
    if magic == _GZIP_MAGIC:
        handle.close()
        return gzip.open(path, "rb")  # type: ignore[return-value]
    return handle


@dataclass(frozen=True)
class RawRecord:
    """One framed record: where it came from and its payload bytes."""

    path: Path
    index: int
    offset: int  # [bytes] of the header in the (uncompressed) stream
    data: bytes


def _iter_framed(path: Path, check_crc: bool, start_offset: int = 0,
                 start_index: int = 0) -> Iterator[RawRecord | RecordError]:
    """Records and errors as values, in file order from ``start_offset`` (the header of record
    ``start_index``); ends after an unrecoverable error."""
    if not path.is_file():
        yield RecordError(path, None, "no such file", recoverable=False)
        return
    if path.stat().st_size == 0:
        yield RecordError(path, None, "file is empty", recoverable=False)
        return
    with _open(path) as handle:
        index = start_index
        offset = start_offset
        if offset:
            handle.seek(offset)  # gzip streams seek by decompressing forward
        while True:
            try:
                header = handle.read(_HEADER.size)
                if not header:
                    return
                if len(header) < _HEADER.size:
                    yield RecordError(path, index, f"truncated: header has {len(header)} of "
                                      f"{_HEADER.size} bytes at offset {offset}", recoverable=False)
                    return
                length, length_crc = _HEADER.unpack(header)
                if check_crc and masked_crc32c(header[:8]) != length_crc:
                    yield RecordError(path, index, f"CRC mismatch in the length header at offset "
                                      f"{offset}: not a TFRecord file, or corrupt", recoverable=False)
                    return
                if length > MAX_RECORD_BYTES:
                    yield RecordError(path, index, f"implausible record length {length}",
                                      recoverable=False)
                    return
                data = handle.read(length)
                footer = handle.read(_FOOTER.size)
            except (OSError, EOFError, zlib.error) as error:
                yield RecordError(path, index, f"cannot decompress: {error}", recoverable=False)
                return
            if len(data) < length or len(footer) < _FOOTER.size:
                yield RecordError(path, index, f"truncated: record needs {length} data bytes, "
                                  f"file ends after {len(data)}", recoverable=False)
                return
            if check_crc and masked_crc32c(data) != _FOOTER.unpack(footer)[0]:
                yield RecordError(path, index, "CRC mismatch in the record data")
            else:
                yield RawRecord(path, index, offset, data)
            offset += _HEADER.size + length + _FOOTER.size
            index += 1


def iter_records(path: str | os.PathLike[str], check_crc: bool = True) -> Iterator[RawRecord]:
    """Yield the records of one shard lazily (one record in memory at a time).

    Raises:
        RecordError: a missing or empty file, a truncated record, a CRC mismatch, a bad gzip
            stream.
    """
    for item in _iter_framed(Path(path), check_crc):
        if isinstance(item, RecordError):
            raise item
        yield item


def read_record_at(path: str | os.PathLike[str], index: int, offset: int, check_crc: bool = True) -> RawRecord:
    """Record ``index`` of a shard, whose header starts at byte ``offset`` of the (uncompressed) stream.

    Raises:
        RecordError: as ``iter_records``, or when the file ends before that record.
    """
    for item in _iter_framed(Path(path), check_crc, offset, index):
        if isinstance(item, RecordError):
            raise item
        return item
    raise RecordError(Path(path), index, f"no record at offset {offset}: the file ends before it",
                      recoverable=False)


def iter_records_resuming(path: str | os.PathLike[str], errors: list[RecordError],
                          check_crc: bool = True) -> Iterator[RawRecord]:
    """Like ``iter_records`` but appends errors to ``errors`` and goes on where framing allows.

    A record with bad data CRC is skipped; lost framing (bad length, truncation) ends the file.
    """
    for item in _iter_framed(Path(path), check_crc):
        if isinstance(item, RecordError):
            errors.append(item)
        else:
            yield item


def write_records(path: str | os.PathLike[str], payloads: Iterable[bytes],
                  compress: bool = False) -> int:
    """Write payloads as a TFRecord shard (gzip when ``compress``); returns the record count.

    The file appears under its name only once complete (written to a temporary, then renamed).
    Gzip output carries no timestamp, so the same payloads give the same bytes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    count = 0
    with open(temporary, "wb") as raw:
        handle: BinaryIO = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") if compress else raw  # type: ignore[assignment]
        for payload in payloads:
            length = struct.pack("<Q", len(payload))
            handle.write(length)
            handle.write(struct.pack("<I", masked_crc32c(length)))
            handle.write(payload)
            handle.write(struct.pack("<I", masked_crc32c(payload)))
            count += 1
        if compress:
            handle.close()
    os.replace(temporary, path)
    return count
