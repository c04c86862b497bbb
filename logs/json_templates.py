"""JSON messages of a fixed layout, filled from number arrays and framed as MCAP Message
records in one compiled call.

A *template* is a message whose numbers are left open: it is written as the ordinary dict,
with :data:`F` (a float), :data:`I` (an integer) or :data:`B` (a boolean) in place of each
value, and :meth:`TemplateSet.add` serialises it with orjson -- so its keys, their order and
separators are exactly those orjson gives the filled dict. :func:`assemble` then writes many
messages at once into one byte buffer: for each, the MCAP Message record header
(opcode 0x05, record length, channel id, sequence, log and publish time -- the layout
``mcap.records.Message.write`` produces) and the template's literal pieces with the values in
between:

* floats come pre-formatted: ``orjson.dumps`` of the flat float64 array of all values (one C
  call, the same shortest round-trip digits orjson writes for a Python float in a dict); a
  non-finite value, which orjson writes as ``null``, becomes the log's string ``"nan"``,
  ``"inf"`` or ``"-inf"`` (:func:`logs.recorder.finite_or_str`);
* integers and booleans are written by the kernel (decimal; ``true``/``false``).

The result is byte for byte what ``orjson.dumps(logs.recorder.clean(filled dict))`` gives
(tests/test_bulk_log.py), without one Python object per message or number.
"""

from __future__ import annotations

import math
import re

import numpy as np
import orjson
from numba import njit

#: placeholders of a template dict: a float, an integer, a boolean
F, I, B = "\x01F", "\x01I", "\x01B"
K_F, K_I, K_B = 0, 1, 2
_KINDS = {b"F": K_F, b"I": K_I, b"B": K_B}
_PLACEHOLDER = re.compile(rb'"\\u0001([FIB])"')
#: MCAP Message record header bytes: opcode (1), record length (8), channel (2), sequence (4),
#: log time (8), publish time (8)
HEADER_BYTES = 31


class TemplateSet:
    """Templates numbered in the order added; :meth:`arrays` is what :func:`assemble` reads."""

    def __init__(self):
        self._lits: list[bytes] = []  # literal pieces, all templates
        self._kinds: list[int] = []  # placeholder kinds, all templates
        self._runs: list[int] = []  # values per placeholder (a run of floats: several)
        self.first_piece: list[int] = []  # per template: index of its first piece
        self.n_placeholders: list[int] = []
        self.counts: list[tuple[int, int]] = []  # per template: (floats, integers+booleans)

    def add(self, msg: dict) -> int:
        """Add the template of ``msg`` (a dict with :data:`F`/:data:`I`/:data:`B` as values);
        returns its id."""
        parts = _PLACEHOLDER.split(orjson.dumps(msg))
        lits, kinds = parts[0::2], [_KINDS[k] for k in parts[1::2]]
        # a run of floats separated by bare commas ("[F,F,F]") is one placeholder: orjson's
        # text of consecutive values already has those commas
        ml, mk, mr = [lits[0]], [], []
        for i, k in enumerate(kinds):
            if k == K_F and mk and mk[-1] == K_F and ml[-1] == b",":
                ml[-1] = lits[i + 1]
                mr[-1] += 1
            else:
                mk.append(k)
                mr.append(1)
                ml.append(lits[i + 1])
        nf = sum(r for k, r in zip(mk, mr) if k == K_F)
        lits, kinds = ml, mk
        tid = len(self.first_piece)
        self.first_piece.append(len(self._lits))
        self.n_placeholders.append(len(kinds))
        self._lits.extend(lits)
        self._kinds.extend(kinds)
        self._runs.extend(mr)
        self.counts.append((nf, sum(1 for k in kinds if k != K_F)))
        return tid

    def literal_bytes(self, tid: int) -> int:
        """Bytes of template ``tid`` without its values."""
        p = self.first_piece[tid]
        return sum(len(x) for x in self._lits[p:p + self.n_placeholders[tid] + 1])

    def arrays(self) -> tuple:
        """``(text, piece_start, piece_end, kinds, runs, first_piece, n_placeholders, literal_len)``:
        all literal pieces in one uint8 array, and the index arrays of :func:`assemble`."""
        text = np.frombuffer(b"".join(self._lits), dtype=np.uint8).copy()
        ends = np.cumsum([len(x) for x in self._lits], dtype=np.int64)
        starts = ends - np.array([len(x) for x in self._lits], dtype=np.int64)
        lit = np.array([self.literal_bytes(t) for t in range(len(self.first_piece))], dtype=np.int64)
        return (text, starts, ends, np.array(self._kinds, dtype=np.int64), np.array(self._runs, dtype=np.int64), np.array(self.first_piece, dtype=np.int64),
                np.array(self.n_placeholders, dtype=np.int64), lit)


def float_text(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """orjson's text of a flat float64 array (``[a,b,...]``) as uint8, and the start of each
    token (one past the last: ``len(values) + 1`` entries), for :func:`assemble`."""
    ft = np.frombuffer(orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY), dtype=np.uint8)
    tok = np.empty(len(values) + 1, dtype=np.int64)
    tok[0] = 1
    if len(values):
        tok[1:] = np.flatnonzero((ft == 44) | (ft == 93)) + 1
    return ft, tok


@njit(cache=True)
def _put_u64(out, o, v):
    for b in range(8):
        out[o + b] = (v >> (8 * b)) & 0xFF


@njit(cache=True)
def _put_int(out, o, v):
    """Decimal digits of the int64 ``v`` at ``out[o:]``; returns the new offset."""
    if v < 0:
        out[o] = 45  # '-'
        o += 1
        u = -v
    else:
        u = v
    n = 1
    x = u
    while x >= 10:
        x //= 10
        n += 1
    for d in range(n - 1, -1, -1):
        out[o + d] = 48 + u % 10
        u //= 10
    return o + n


@njit(cache=True)
def _copy(out, w, src, a, n):
    for i in range(n):
        out[w + i] = src[a + i]
    return w + n


@njit(cache=True, nogil=True)  # the chunk and margin workers run meanwhile
def assemble(out, m_tid, m_ch, m_tns, n_msg, values, ftext, tok, ints, seq, text, pstart, pend, kinds, runs, first_piece, nph, offsets):
    """MCAP Message records of ``n_msg`` messages into ``out`` (uint8, large enough: see
    :func:`bound`); returns the bytes written.

    Message ``m`` is template ``m_tid[m]`` on channel ``m_ch[m]`` at log time ``m_tns[m]``
    [ns]; its sequence number is ``seq[channel]`` (advanced). Its values are the next ones of
    ``values``/``ftext``/``tok`` (floats, in order; :func:`float_text` of ``values``) and
    of ``ints`` (integers and booleans, in order). ``offsets[m]`` gets the record's offset in
    ``out``."""
    nulls = False  # any non-finite value (orjson's null)?
    for i in range(len(values)):
        if not math.isfinite(values[i]):
            nulls = True
            break
    # the last two integers written (a message's timestamp: sec, nsec) and where: copied, not re-formatted
    c0v, c0w, c0n, c1v, c1w, c1n = -1, 0, 0, -1, 0, 0
    o = 0
    fi = 0
    ii = 0
    for m in range(n_msg):
        offsets[m] = o
        ch = m_ch[m]
        t = m_tns[m]
        out[o] = 5
        out[o + 9] = ch & 0xFF
        out[o + 10] = (ch >> 8) & 0xFF
        s = seq[ch]
        seq[ch] = s + 1
        for b in range(4):
            out[o + 11 + b] = (s >> (8 * b)) & 0xFF
        _put_u64(out, o + 15, t)
        _put_u64(out, o + 23, t)
        body = o + 31
        w = body
        tid = m_tid[m]
        p0 = first_piece[tid]
        k = nph[tid]
        kb = p0 - tid  # its first placeholder kind (k placeholders, k + 1 pieces per template)
        for j in range(k + 1):
            a = pstart[p0 + j]
            n = pend[p0 + j] - a
            w = _copy(out, w, text, a, n)
            if j == k:
                break
            kind = kinds[kb + j]
            if kind == 0:  # floats: their tokens (a run: one span of ftext, commas included)
                r = runs[kb + j]
                a = tok[fi]
                n = tok[fi + r] - 1 - a
                if not nulls:
                    w = _copy(out, w, ftext, a, n)
                    fi += r
                else:
                    for q in range(r):
                        if q > 0:
                            out[w] = 44
                            w += 1
                        w = _put_float(out, w, ftext, tok, values, fi)
                        fi += 1
            elif kind == 1:
                v = ints[ii]
                if v == c0v:
                    w = _copy(out, w, out, c0w, c0n)
                elif v == c1v:
                    w = _copy(out, w, out, c1w, c1n)
                else:
                    w2 = _put_int(out, w, v)
                    c0v, c0w, c0n = c1v, c1w, c1n
                    c1v, c1w, c1n = v, w, w2 - w
                    w = w2
                ii += 1
            else:
                if ints[ii] != 0:
                    out[w:w + 4] = _TRUE
                    w += 4
                else:
                    out[w:w + 5] = _FALSE
                    w += 5
                ii += 1
        _put_u64(out, o + 1, 22 + (w - body))
        o = w
    return o


@njit(cache=True)
def _put_float(out, w, ftext, tok, values, fi):
    """Float ``fi``'s token at ``out[w:]`` (a non-finite one as the log's string)."""
    a = tok[fi]
    n = tok[fi + 1] - 1 - a
    if ftext[a] == 110:  # 'n' of null
        v = values[fi]
        if v != v:
            out[w:w + 5] = _NAN
            return w + 5
        if v > 0:
            out[w:w + 5] = _INF
            return w + 5
        out[w:w + 6] = _NINF
        return w + 6
    return _copy(out, w, ftext, a, n)


_NAN = np.frombuffer(b'"nan"', dtype=np.uint8).copy()
_INF = np.frombuffer(b'"inf"', dtype=np.uint8).copy()
_NINF = np.frombuffer(b'"-inf"', dtype=np.uint8).copy()
_TRUE = np.frombuffer(b"true", dtype=np.uint8).copy()
_FALSE = np.frombuffer(b"false", dtype=np.uint8).copy()


def bound(n_msg: int, literal_total: int, n_floats: int, n_ints: int) -> int:
    """An upper bound of :func:`assemble`'s output: headers, literals, 24 bytes per float
    (orjson's longest: ``-2.2250738585072014e-308``, or ``"-inf"``) and 20 per integer."""
    return n_msg * HEADER_BYTES + literal_total + 26 * n_floats + 21 * n_ints
