"""The compiled loops of the columnar reader (io.columnar): record index, channel selection,
the CDR JointState parser, channel statistics, times in seconds.

A module of their own so that io.columnar loads numba only when it reads columns or a log
too long for its Python indexer (``info`` on a small log loads no numba).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.io.columnar import (
    _MSG_DATA,
    _MSG_LOG_TIME,
    _MSG_PUBLISH_TIME,
    _OP_CHANNEL,
    _OP_MESSAGE,
    _OP_SCHEMA,
    FloatArray,
    IntArray,
    accumulate,
)


@jit
def _u32(buf: NDArray[np.uint8], p: int) -> int:
    """Little-endian uint32 at p, as int64: numba's int() of a uint8 is a uint64, and uint64
    mixed with int64 is float64 (which rounded epoch stamps to 256 ns)."""
    value = (
        np.int64(buf[p])
        | (np.int64(buf[p + 1]) << 8)
        | (np.int64(buf[p + 2]) << 16)
        | (np.int64(buf[p + 3]) << 24)
    )
    return int(value)


@jit
def _u64(buf: NDArray[np.uint8], p: int) -> int:
    return _u32(buf, p) | (_u32(buf, p + 4) << 32)


@jit
def index_records(
    buf: NDArray[np.uint8],
    channel_id: IntArray,
    log_time: IntArray,
    publish_time: IntArray,
    start: IntArray,
    length: IntArray,
    definitions: IntArray,
) -> int:
    """Message records of a decompressed chunk into the arrays, and the number of Schema and
    Channel records into definitions[0]; returns the number of messages, or -1 if a record
    runs past the end (damaged)."""
    n = buf.shape[0]
    pos = 0
    count = 0
    definitions[0] = 0
    while pos + 9 <= n:
        op = buf[pos]
        rec_len = _u64(buf, pos + 1)
        body = pos + 9
        if rec_len < 0 or body + rec_len > n:
            return -1
        if op == _OP_MESSAGE and rec_len >= _MSG_DATA:
            if count >= channel_id.shape[0]:
                return -2
            channel_id[count] = int(buf[body]) | (int(buf[body + 1]) << 8)
            log_time[count] = _u64(buf, body + _MSG_LOG_TIME)
            publish_time[count] = _u64(buf, body + _MSG_PUBLISH_TIME)
            start[count] = body + _MSG_DATA
            length[count] = rec_len - _MSG_DATA
            count += 1
        elif op == _OP_SCHEMA or op == _OP_CHANNEL:  # noqa: SIM109 (compiled: no tuple)
            definitions[0] += 1
        pos = body + rec_len
    return count


@jit
def seconds_since(times_ns: IntArray, origin_ns: int) -> FloatArray:
    """(times_ns - origin_ns) * 1e-9: the integer difference (exact), then seconds."""
    out = np.empty(times_ns.shape[0])
    for k in range(times_ns.shape[0]):
        out[k] = float(times_ns[k] - origin_ns) * 1e-9
    return out


@jit
def select_channel(
    channel: int,
    cid: IntArray,
    start: IntArray,
    length: IntArray,
    log_time: IntArray,
    publish_time: IntArray,
    out: IntArray,
) -> int:
    """The messages of one channel: out[0..3, :m] = start, length, log_time, publish_time."""
    m = 0
    for k in range(cid.shape[0]):
        if cid[k] == channel:
            out[0, m] = start[k]
            out[1, m] = length[k]
            out[2, m] = log_time[k]
            out[3, m] = publish_time[k]
            m += 1
    return m


@jit
def _align(p: int, base: int, a: int) -> int:
    r = (p - base) % a
    return p if r == 0 else p + a - r


@jit
def parse_joint_states(
    buf: NDArray[np.uint8],
    start: IntArray,
    length: IntArray,
    index: int,
    name: NDArray[np.uint8],
    stamp: IntArray,
    values: FloatArray,
    present: NDArray[np.bool_],
    ok: NDArray[np.bool_],
) -> None:
    """header.stamp and position, velocity, effort [index or name] of CDR JointStates.

    One pass per message fills values[m, 0..2] and present[m, 0..2] (False where that array
    has no such entry).
    ``ok`` is False for a message this parser cannot read (big endian, malformed, joint not
    found); the caller falls back to the stock decoder for those.
    """
    # np.int64, not literals: _align compiles once, not once per constant
    four: int = np.int64(4)  # type: ignore[assignment]
    eight: int = np.int64(8)  # type: ignore[assignment]
    for m in range(start.shape[0]):
        s = start[m]
        end = s + length[m]
        ok[m] = False
        for a in range(3):
            values[m, a] = math.nan
            present[m, a] = False
        if length[m] < 12 or buf[s + 1] != 1:
            continue
        base = s + 4
        p = base
        sec = _u32(buf, p)
        if sec >= 2**31:
            sec -= 2**32
        nsec = _u32(buf, p + 4)
        p += 8
        flen = _u32(buf, p)
        p += 4 + flen
        p = _align(p, base, four)
        if p + 4 > end:
            continue
        n_names = _u32(buf, p)
        p += 4
        found = index
        bad = False
        for k in range(n_names):
            p = _align(p, base, four)
            if p + 4 > end:
                bad = True
                break
            slen = _u32(buf, p)
            p += 4
            if p + slen > end:
                bad = True
                break
            if index < 0 and slen - 1 == name.shape[0] and found < 0:
                same = True
                for c in range(name.shape[0]):
                    if buf[p + c] != name[c]:
                        same = False
                        break
                if same:
                    found = k
            p += slen
        if bad or found < 0:
            continue
        for a in range(3):
            p = _align(p, base, four)
            if p + 4 > end:
                bad = True
                break
            count = _u32(buf, p)
            p += 4
            if count > 0:
                p = _align(p, base, eight)
            if p + 8 * count > end:
                bad = True
                break
            if found < count:
                q = p + 8 * found
                values[m, a] = buf[q : q + 8].view(np.float64)[0]
                present[m, a] = True
            p += 8 * count
        if bad:
            continue
        stamp[m] = sec * 1_000_000_000 + nsec
        ok[m] = True


_accumulate = jit(accumulate)
