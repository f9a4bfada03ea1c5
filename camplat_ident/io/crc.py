"""CRC-32 of MCAP records: zlib-ng's (SIMD, about 10 GB/s here) with the standard library's
(about 2 GB/s; the same values) as the fallback. A one-hour log has 1.4 GB of chunk data to
check on reading and to checksum on writing."""

from __future__ import annotations

try:
    from zlib_ng.zlib_ng import crc32
except ImportError:  # pragma: no cover - zlib-ng is a dependency
    from zlib import crc32

__all__ = ["crc32"]
