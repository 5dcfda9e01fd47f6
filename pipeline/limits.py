"""How much a log may make the readers decompress, and decompression that keeps to it.

A compressed chunk of a few hundred kilobytes can claim, or hold, gigabytes (a
decompression bomb). Every chunk and record is checked against :class:`ReadLimits`
twice: its claimed size before anything is allocated, and its actual size while it is
decompressed, in a stream that stops one byte past what it may hold. The total
decompressed per log is counted too. Peak memory of a read therefore stays within a few
times ``ReadLimits.chunk_bytes`` plus what the wanted topics hold.
"""

from __future__ import annotations

import bz2
import io
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import zstandard

from ..core.errors import LimitError

MiB = 1 << 20


@dataclass(frozen=True)
class ReadLimits:
    """Sizes a log may not exceed: bytes decompressed, and how far its schemas (ULog
    formats, ROS message definitions) may nest and how many fields they may flatten to
    (before a reader builds one object per field)."""

    chunk_bytes: int = 256 * MiB  # one chunk or record
    log_bytes: int = 8192 * MiB  # everything read from one log
    schema_depth: int = 16  # nesting levels of one type
    schema_fields: int = 50_000  # flattened fields: a ULog's subscriptions, a ROS type


@dataclass
class Budget:
    """What one log has decompressed so far, against its limits."""

    path: Path
    limits: ReadLimits = field(default_factory=ReadLimits)
    used: int = 0

    def check_claim(self, what: str, claimed: int) -> None:
        """Refuse a chunk or record that says it is larger than the limit."""
        if claimed > self.limits.chunk_bytes:
            raise LimitError(
                f"{self.path}: {what} claims {claimed / MiB:.1f} MiB decompressed, more than "
                f"the limit of {self.limits.chunk_bytes / MiB:.0f} MiB per chunk (a damaged "
                "or hostile file; for a real one raise the profile's [limits] chunk_mib)"
            )

    def take(self, n: int) -> None:
        """Count ``n`` more decompressed bytes; refuse the log past its total limit."""
        self.used += n
        if self.used > self.limits.log_bytes:
            raise LimitError(
                f"{self.path}: more than {self.limits.log_bytes / MiB:.0f} MiB decompressed, "
                "the limit per log (the profile's [limits] log_mib)"
            )

    def decompress(self, what: str, kind: str, data: bytes, claimed: int | None) -> bytes:
        """``data`` decompressed (``kind``: ``""``/``none``, ``zstd``, ``lz4``, ``bz2``),
        at most ``claimed`` bytes (or the chunk limit) and exactly ``claimed`` when given."""
        cap = self.limits.chunk_bytes if claimed is None else claimed
        if claimed is not None:
            self.check_claim(what, claimed)
        if kind in ("", "none"):
            out = data
        elif kind == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data))
            out = reader.read(cap + 1)
        elif kind == "lz4":
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=cap + 1)
        elif kind == "bz2":
            out = bz2.BZ2Decompressor().decompress(data, max_length=cap + 1)
        else:
            raise ValueError(f"unknown compression {kind!r}")
        if len(out) > cap:
            raise LimitError(
                f"{self.path}: {what} decompresses to more than "
                + (f"the {claimed} bytes it claims" if claimed is not None else
                   f"the limit of {cap / MiB:.0f} MiB per chunk")
            )  # fmt: skip
        if claimed is not None and len(out) != claimed:
            raise ValueError(f"{what} decompresses to {len(out)} bytes, not the {claimed} claimed")
        self.take(len(out))
        return out
