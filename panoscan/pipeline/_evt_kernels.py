"""Numba decoders of Prophesee's EVT 2.0 and EVT 3.0 words (written from Prophesee's format documentation).

Each kernel decodes words from ``start`` until the output arrays are (nearly) full or the words run out,
carrying the decoder state (time base, current row, vector base) in a small int64 array so a file is
decoded in bounded chunks. They return ``(events written, next word index, error word index or -1)``.

EVT 2.0 (32-bit little-endian words, type in bits 31..28):
  0x0 CD_OFF / 0x1 CD_ON: bits 27..22 time LSB (6 bits), 21..11 x, 10..0 y; t = time_high << 6 | lsb.
  0x8 EVT_TIME_HIGH: bits 27..0, the time's upper 28 bits.  0xA EXT_TRIGGER, 0xE OTHERS, 0xF CONTINUED:
  no CD event.  Any other type is corrupt data.
EVT 3.0 (16-bit little-endian words, type in bits 15..12):
  0x0 EVT_ADDR_Y (y in 10..0), 0x2 EVT_ADDR_X (polarity bit 11, x in 10..0: one event),
  0x3 VECT_BASE_X (polarity bit 11, base x in 10..0), 0x4 VECT_12 (12-bit mask: events at base + i, then
  base += 12), 0x5 VECT_8 (8-bit mask, base += 8), 0x6 EVT_TIME_LOW (12 bits), 0x8 EVT_TIME_HIGH (12 bits;
  t = high << 12 | low, 24 bits, which wrap: a high value below the previous one adds 2^24),
  0x7 CONTINUED_4, 0xA EXT_TRIGGER, 0xE OTHERS, 0xF CONTINUED_12: no CD event.  Types 0x1, 0x9, 0xB, 0xC, 0xD
  are corrupt data.
Events before the first EVT_TIME_HIGH have no time base and are skipped (counted in ``state``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# state slots
EVT2_TIME_HIGH, EVT2_HAVE_TIME, EVT2_SKIPPED = 0, 1, 2
EVT3_Y, EVT3_BASE_X, EVT3_POL, EVT3_TIME_LOW, EVT3_TIME_HIGH, EVT3_WRAPS, EVT3_HAVE_TIME, EVT3_SKIPPED = range(8)
STATE_LEN = 8


@njit(cache=True, nogil=True)
def decode_evt2(words: np.ndarray, start: int, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray,
                state: np.ndarray) -> tuple[int, int, int]:  # pragma: no cover - compiled
    n = 0
    cap = x.shape[0]
    i = start
    nw = words.shape[0]
    while i < nw and n < cap:
        w = np.uint32(words[i])
        typ = w >> np.uint32(28)
        if typ == 0 or typ == 1:
            if state[EVT2_HAVE_TIME] == 0:
                state[EVT2_SKIPPED] += 1
            else:
                x[n] = (w >> np.uint32(11)) & np.uint32(0x7FF)
                y[n] = w & np.uint32(0x7FF)
                t[n] = (state[EVT2_TIME_HIGH] << 6) | np.int64((w >> np.uint32(22)) & np.uint32(0x3F))
                p[n] = 1 if typ == 1 else -1
                n += 1
        elif typ == 8:
            state[EVT2_TIME_HIGH] = np.int64(w & np.uint32(0x0FFFFFFF))
            state[EVT2_HAVE_TIME] = 1
        elif typ == 0xA or typ == 0xE or typ == 0xF:
            pass
        else:
            return n, i, i
        i += 1
    return n, i, -1


@njit(cache=True, nogil=True)
def decode_evt3(words: np.ndarray, start: int, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray,
                state: np.ndarray) -> tuple[int, int, int]:  # pragma: no cover - compiled
    n = 0
    cap = x.shape[0] - 12  # a vector word writes up to 12 events
    i = start
    nw = words.shape[0]
    while i < nw and n <= cap:
        w = np.int64(words[i])
        typ = w >> 12
        if typ == 0x0:
            state[EVT3_Y] = w & 0x7FF
        elif typ == 0x2 or typ == 0x3:
            pol = 1 if (w >> 11) & 1 else -1
            if typ == 0x3:
                state[EVT3_BASE_X] = w & 0x7FF
                state[EVT3_POL] = pol
            elif state[EVT3_HAVE_TIME] == 0:
                state[EVT3_SKIPPED] += 1
            else:
                x[n] = w & 0x7FF
                y[n] = state[EVT3_Y]
                t[n] = (state[EVT3_WRAPS] << 24) | (state[EVT3_TIME_HIGH] << 12) | state[EVT3_TIME_LOW]
                p[n] = pol
                n += 1
        elif typ == 0x4 or typ == 0x5:
            nbits = 12 if typ == 0x4 else 8
            mask = w & ((1 << nbits) - 1)
            base = state[EVT3_BASE_X]
            if state[EVT3_HAVE_TIME] == 0:
                k = 0
                while k < nbits:
                    if (mask >> k) & 1:
                        state[EVT3_SKIPPED] += 1
                    k += 1
            else:
                tt = (state[EVT3_WRAPS] << 24) | (state[EVT3_TIME_HIGH] << 12) | state[EVT3_TIME_LOW]
                k = 0
                while k < nbits:
                    if (mask >> k) & 1:
                        x[n] = base + k
                        y[n] = state[EVT3_Y]
                        t[n] = tt
                        p[n] = state[EVT3_POL]
                        n += 1
                    k += 1
            state[EVT3_BASE_X] = base + nbits
        elif typ == 0x6:
            state[EVT3_TIME_LOW] = w & 0xFFF
        elif typ == 0x8:
            hi = w & 0xFFF
            if state[EVT3_HAVE_TIME] == 1 and hi < state[EVT3_TIME_HIGH]:
                state[EVT3_WRAPS] += 1
            state[EVT3_TIME_HIGH] = hi
            state[EVT3_HAVE_TIME] = 1
        elif typ == 0x7 or typ == 0xA or typ == 0xE or typ == 0xF:
            pass
        else:
            return n, i, i
        i += 1
    return n, i, -1


@njit(cache=True, nogil=True)
def decode_ncaltech(raw: np.ndarray, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray,
                    state: np.ndarray) -> int:  # pragma: no cover - compiled
    """N-MNIST / N-Caltech101 40-bit events; ``state[0]`` = time-overflow events seen so far.

    Byte 0 x, byte 1 y, byte 2 bit 7 polarity (1 = ON), bits 22..0 of bytes 2-4 the time in us. A row
    ``y == 240`` is a time-overflow marker (not an event): every later time gains 2^13 us (the
    datasets' published reader).
    """
    n = 0
    ne = raw.shape[0] // 5
    for k in range(ne):
        b0 = np.int64(raw[5 * k])
        b1 = np.int64(raw[5 * k + 1])
        b2 = np.int64(raw[5 * k + 2])
        if b1 == 240:
            state[0] += 1
            continue
        x[n] = b0
        y[n] = b1
        p[n] = 1 if (b2 >> 7) & 1 else -1
        t[n] = (((b2 & 0x7F) << 16) | (np.int64(raw[5 * k + 3]) << 8) | np.int64(raw[5 * k + 4])) \
            + state[0] * 8192
        n += 1
    return n
