"""The bench UDP link's datagram work in compiled code: HMAC-SHA256 tags, pack/parse, send/recv (issue 14).

worker/udp_bench.py does the exchange in Python (struct, hashlib, socket); this is the same exchange in nopython
numba, so the compiled 4 kHz loop (worker/paced.py) can run it with the GIL released. The bytes are exactly those
of docs/bench-protocol.md: `<4sQIq` header (magic, session u64, seq u32, tick i64), f64 values, then the 16-byte
tag, HMAC-SHA256 (RFC 2104) over every byte before it, truncated (bench_auth.Mac is the Python reference).

Nothing here allocates (`_nrt=False`: an allocation added later fails to compile instead of slowing the tick):
- `state` (mac_state): the key's HMAC midstates, the SHA-256 state after the key XOR ipad block and after the key
  XOR opad block, 2 x 8 uint32 words, made once per key in Python; a tag then costs three compressions for a
  tick's 112-byte body (two inner, one outer), none for the key;
- `scratch` (make_scratch): the compression's message schedule and working state;
- `buf`: a uint8 array the datagram is built or parsed in (np.frombuffer of a bytearray works).
Sizes come from the value arrays' shapes (11 setpoints, 16 reply values), so this module imports neither sim nor
the bench, and stays quick to import and to compile. Once the compiled loop calls these, this file belongs in
rt_worker/__init__._NUMBA_IN_PURE_DIRS: numba's cache of paced.py does not notice an edit here.

From Python, give a session as np.uint64: a plain int above 2**63 reaching a dispatcher that already holds an
int64 compilation is converted to int64 and raises OverflowError. Compiled callers may hold it in an int64 slot
(ctl): only its 64 bits count.

Integer typing: numba widens uint32 arithmetic to 64 bits and turns a uint64/int64 mix into float64, so the hash
works in uint64 with np.uint64 constants and masks to 32 bits after each addition and rotation.
"""

from __future__ import annotations

import hashlib

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from rt_worker.jit import helper
from rt_worker.worker.bench_auth import TAG_BYTES

_JIT = {"cache": True, "nogil": True, "_nrt": False, "no_cfunc_wrapper": True}

HEADER_BYTES = 24  # struct "<4sQIq"
SETP_MAGIC, WARMUP_MAGIC, MEAS_MAGIC = b"TILs", b"TILw", b"TILm"
_M_SETP, _M_WARM, _M_MEAS = (np.uint64(int.from_bytes(m, "little")) for m in (SETP_MAGIC, WARMUP_MAGIC, MEAS_MAGIC))

# statuses of parse_reply / parse_request
OK = 0
WRONG_SIZE = 1      # rejected (doc: wrong size, bad tag, another magic or another session)
BAD_TAG = 2         # rejected
BAD_MAGIC = 3       # rejected
OTHER_SESSION = 4   # rejected
OTHER_SEQ = 5       # worker side: a reply to another request: late
OLD_SEQ = 6         # bench side: seq <= the last accepted one: a replay (or reordered), dropped

MSG_TRUNC = 0x20     # recv: return the datagram's real length even when it did not fit (a too-long one is seen)
MSG_DONTWAIT = 0x40  # never block the loop, whatever mode the Python socket is in
EAGAIN = 11          # udp_recv returns -EAGAIN when nothing is there

_U32 = np.uint64(0xFFFFFFFF)
_FF = np.uint64(0xFF)
_B80 = np.uint64(0x80)
_Z = np.uint64(0)
_K = np.array([
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
], dtype=np.uint64)  # uint64: a frozen global array, read without a cast in the rounds
_IV = np.array([0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19],
               dtype=np.uint32)

# scratch layout (uint32): message schedule W[0:64], then the running hash H[64:72]
_W, _H, N_SCRATCH = 0, 64, 72


def make_scratch() -> np.ndarray:
    """The work array every tag, pack and parse call takes (one per thread)."""
    return np.zeros(N_SCRATCH, dtype=np.uint32)


def datagram_size(n_values: int) -> int:
    """Bytes of a datagram with n f64 values: 128 for a tick's 11 setpoints, 168 for a reply's 16 values."""
    return HEADER_BYTES + 8 * n_values + TAG_BYTES


# --- SHA-256 (FIPS 180-4) ---------------------------------------------------------------------------------------

@intrinsic
def _rotr32(typingctx, x, n):
    """32-bit rotate right of x (uint64 holding 32 bits) by n: LLVM's funnel shift, one `ror` instruction. The
    shift-or-mask form in uint64 was not recognised as a rotate: a block took 320 ns instead of 235."""
    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i32, [i32, i32, i32]), "llvm.fshr.i32")
        a = builder.trunc(args[0], i32)
        return builder.zext(builder.call(fn, [a, a, builder.trunc(args[1], i32)]), ir.IntType(64))
    return types.uint64(types.uint64, types.uint64), codegen


@helper
def _rotr(x, n):
    return _rotr32(x, np.uint64(n))


@njit(**_JIT)
def _compress(h, ho, w):
    """One block: h[ho:ho+8] absorbs the 16 big-endian words in w[0:16] (w[16:64] is overwritten)."""
    for t in range(16, 64):
        x, y = np.uint64(w[t - 15]), np.uint64(w[t - 2])
        s0 = _rotr(x, 7) ^ _rotr(x, 18) ^ (x >> np.uint64(3))
        s1 = _rotr(y, 17) ^ _rotr(y, 19) ^ (y >> np.uint64(10))
        w[t] = (np.uint64(w[t - 16]) + s0 + np.uint64(w[t - 7]) + s1) & _U32
    a, b, c, d = np.uint64(h[ho]), np.uint64(h[ho + 1]), np.uint64(h[ho + 2]), np.uint64(h[ho + 3])
    e, f, g, hh = np.uint64(h[ho + 4]), np.uint64(h[ho + 5]), np.uint64(h[ho + 6]), np.uint64(h[ho + 7])
    for t in range(64):
        t1 = hh + (_rotr(e, 6) ^ _rotr(e, 11) ^ _rotr(e, 25)) + ((e & f) ^ (~e & g & _U32)) + _K[t] + np.uint64(w[t])
        t2 = (_rotr(a, 2) ^ _rotr(a, 13) ^ _rotr(a, 22)) + ((a & b) ^ (a & c) ^ (b & c))
        hh, g, f, e = g, f, e, (d + t1) & _U32
        d, c, b, a = c, b, a, (t1 + t2) & _U32
    h[ho] = (np.uint64(h[ho]) + a) & _U32
    h[ho + 1] = (np.uint64(h[ho + 1]) + b) & _U32
    h[ho + 2] = (np.uint64(h[ho + 2]) + c) & _U32
    h[ho + 3] = (np.uint64(h[ho + 3]) + d) & _U32
    h[ho + 4] = (np.uint64(h[ho + 4]) + e) & _U32
    h[ho + 5] = (np.uint64(h[ho + 5]) + f) & _U32
    h[ho + 6] = (np.uint64(h[ho + 6]) + g) & _U32
    h[ho + 7] = (np.uint64(h[ho + 7]) + hh) & _U32


@njit(**_JIT)
def _load_block(w, buf, n, k, last, bitlen):
    """w[0:16] = block k of buf[:n] as SHA-256 pads it (0x80, zeros, the 64-bit bit length in the last block)."""
    base = 64 * k
    if base + 64 <= n:  # a full block of data: no per-byte tests
        for i in range(16):
            p = base + 4 * i
            w[i] = ((np.uint64(buf[p]) << np.uint64(24)) | (np.uint64(buf[p + 1]) << np.uint64(16))
                    | (np.uint64(buf[p + 2]) << np.uint64(8)) | np.uint64(buf[p + 3]))
        return
    for i in range(14 if last else 16):
        v = _Z
        for j in range(4):
            p = base + 4 * i + j
            b = _Z
            if p < n:
                b = np.uint64(buf[p])
            elif p == n:
                b = _B80
            v = (v << np.uint64(8)) | b
        w[i] = v
    if last:
        w[14] = bitlen >> np.uint64(32)
        w[15] = bitlen & _U32


@njit(**_JIT)
def _hmac(state, buf, n, scratch):
    """scratch[_H:_H+8] = HMAC-SHA256 of buf[:n] with the key whose midstates are `state`."""
    for i in range(8):
        scratch[_H + i] = state[i]
    nblk = (n + 8) // 64 + 1  # data, 0x80, 8 length bytes, rounded up to whole blocks
    bitlen = np.uint64(64 + n) * np.uint64(8)  # the ipad block counts
    for k in range(nblk):
        _load_block(scratch, buf, n, k, k == nblk - 1, bitlen)
        _compress(scratch, _H, scratch)
    # outer hash: the opad midstate absorbs the 32-byte inner digest, one padded block (its words need no bytes)
    for i in range(8):
        scratch[_W + i] = scratch[_H + i]
        scratch[_H + i] = state[8 + i]
    scratch[_W + 8] = 0x80000000
    for i in range(9, 15):
        scratch[_W + i] = 0
    scratch[_W + 15] = (64 + 32) * 8
    _compress(scratch, _H, scratch)


@helper
def _tag_byte(scratch, i):
    return (np.uint64(scratch[_H + i // 4]) >> np.uint64(24 - 8 * (i % 4))) & _FF


@njit(**_JIT)
def _absorb(h, ho, block, scratch):
    _load_block(scratch, block, 64, 0, False, _Z)
    _compress(h, ho, scratch)


def mac_state(key: bytes) -> np.ndarray:
    """The key's HMAC midstates (16 uint32 words: after key ^ ipad, after key ^ opad). The link's key is 32 bytes
    (bench_auth.KEY_BYTES, checked where it is loaded); any length works as RFC 2104 has it."""
    key = bytes(key)
    if len(key) > 64:
        key = hashlib.sha256(key).digest()
    block = np.frombuffer(key.ljust(64, b"\0"), dtype=np.uint8)
    state = np.concatenate([_IV, _IV])
    scratch = make_scratch()
    _absorb(state, 0, block ^ np.uint8(0x36), scratch)
    _absorb(state, 8, block ^ np.uint8(0x5C), scratch)
    return state


@njit(**_JIT)
def tag_into(state, buf, n, out_off, scratch):
    """buf[out_off:out_off+16] = the truncated HMAC of buf[:n]. Returns out_off + 16, or -1 (nothing written) if
    buf is too short for either range."""
    if n < 0 or n > buf.shape[0] or out_off < 0 or out_off + TAG_BYTES > buf.shape[0]:
        return -1
    _hmac(state, buf, n, scratch)
    for i in range(TAG_BYTES):
        buf[out_off + i] = _tag_byte(scratch, i)
    return out_off + TAG_BYTES


@njit(**_JIT)
def tag_ok(state, buf, n, scratch):
    """Whether buf[n-16:n] is the tag of buf[:n-16]. All 16 bytes are compared whatever differs (no timing leak
    of how much of a forged tag was right)."""
    if n < TAG_BYTES or n > buf.shape[0]:
        return False
    m = n - TAG_BYTES
    _hmac(state, buf, m, scratch)
    diff = _Z
    for i in range(TAG_BYTES):
        diff |= np.uint64(buf[m + i]) ^ _tag_byte(scratch, i)
    return diff == _Z


# --- datagrams ---------------------------------------------------------------------------------------------------

@intrinsic
def _f64_bits(typingctx, x):
    """The IEEE 754 bits of a double (a register bitcast: no memory, no allocation)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.uint64(types.float64), codegen


@intrinsic
def _bits_f64(typingctx, u):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.uint64), codegen


@helper
def _put(buf, off, v, nbytes):
    """Little-endian store of the low nbytes of v (uint64); LLVM merges the byte stores."""
    for i in range(nbytes):
        buf[off + i] = (v >> np.uint64(8 * i)) & _FF


@helper
def _get(buf, off, nbytes):
    v = _Z
    for i in range(nbytes):
        v |= np.uint64(buf[off + i]) << np.uint64(8 * i)
    return v


@njit(**_JIT)
def _pack(buf, magic, session, seq, tick, vals, state, scratch):
    body = HEADER_BYTES + 8 * vals.shape[0]
    if buf.shape[0] < body + TAG_BYTES:
        return -1
    _put(buf, 0, magic, 4)
    _put(buf, 4, np.uint64(session), 8)
    _put(buf, 12, np.uint64(seq) & _U32, 4)
    _put(buf, 16, np.uint64(tick), 8)  # i64: the cast keeps the bits (two's complement)
    for i in range(vals.shape[0]):
        _put(buf, HEADER_BYTES + 8 * i, _f64_bits(vals[i]), 8)
    return tag_into(state, buf, body, body, scratch)


@njit(**_JIT)
def _unpack_vals(buf, out):
    for i in range(out.shape[0]):
        out[i] = _bits_f64(_get(buf, HEADER_BYTES + 8 * i, 8))


@njit(**_JIT)
def pack_request(buf, warmup, session, seq, tick, setp, state, scratch):
    """Worker side: a tick (TILs) or warm-up (TILw; the doc's tick there is -1, the caller passes it) of the
    setpoints into buf, tagged. Returns the datagram's length (128 for 11 setpoints), -1 if buf is too short."""
    return _pack(buf, _M_WARM if warmup else _M_SETP, session, seq, tick, setp, state, scratch)


@njit(**_JIT)
def parse_reply(buf, n, session, seq, out, state, scratch):
    """Worker side: buf[:n] as the reply (TILm) to request `seq` of `session`; on OK the values go into out (16:
    7 measurements, 9 bench trace channels), otherwise out is untouched. The checks in udp_bench's order."""
    if n != HEADER_BYTES + 8 * out.shape[0] + TAG_BYTES or n > buf.shape[0]:
        return WRONG_SIZE
    if not tag_ok(state, buf, n, scratch):
        return BAD_TAG
    if _get(buf, 0, 4) != _M_MEAS:
        return BAD_MAGIC
    if _get(buf, 4, 8) != np.uint64(session):
        return OTHER_SESSION
    if _get(buf, 12, 4) != np.uint64(seq) & _U32:
        return OTHER_SEQ
    _unpack_vals(buf, out)
    return OK


@njit(**_JIT)
def parse_request(buf, n, session, last_seq, setp, state, scratch):
    """Bench side: buf[:n] as a tick or warm-up of `session` newer than last_seq. Returns (status, seq, tick,
    is_warmup); seq, tick and is_warmup are 0, 0, False unless OK, and setp is filled only on OK (a warm-up's
    setpoints too: the bench ignores them). The caller keeps last_seq = seq after an OK."""
    if n != HEADER_BYTES + 8 * setp.shape[0] + TAG_BYTES or n > buf.shape[0]:
        return WRONG_SIZE, 0, 0, False
    magic = _get(buf, 0, 4)
    if magic != _M_SETP and magic != _M_WARM:  # magic first, as the server dispatches on it (TILc: control)
        return BAD_MAGIC, 0, 0, False
    if not tag_ok(state, buf, n, scratch):
        return BAD_TAG, 0, 0, False
    if _get(buf, 4, 8) != np.uint64(session):
        return OTHER_SESSION, 0, 0, False
    seq = _get(buf, 12, 4)
    if seq <= np.uint64(last_seq):
        return OLD_SEQ, 0, 0, False
    _unpack_vals(buf, setp)
    return OK, np.int64(seq), np.int64(_get(buf, 16, 8)), magic == _M_WARM


@njit(**_JIT)
def pack_reply(buf, session, seq, tick, vals, state, scratch):
    """Bench side: the reply (TILm) to request seq/tick carrying vals, tagged. Returns its length (168 for 16)."""
    return _pack(buf, _M_MEAS, session, seq, tick, vals, state, scratch)


# --- libc sockets -------------------------------------------------------------------------------------------------
# External symbols, as paced._clock_gettime: a ctypes function pointer would be a dynamic global, and numba does
# not cache a function that holds one. x86_64 Linux: ssize_t send(int, const void *, size_t, int), recv alike.

def _io_codegen(name):
    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(64), [ir.IntType(32), i8p, ir.IntType(64), ir.IntType(32)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, name)
        return builder.call(fn, [args[0], builder.inttoptr(args[1], i8p), args[2], args[3]])
    return codegen


@intrinsic
def _send(typingctx, fd, ptr, n, flags):
    return types.int64(types.int32, types.intp, types.int64, types.int32), _io_codegen("send")


@intrinsic
def _recv(typingctx, fd, ptr, n, flags):
    return types.int64(types.int32, types.intp, types.int64, types.int32), _io_codegen("recv")


@intrinsic
def _errno(typingctx):
    """errno of this thread: *__errno_location()."""
    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32).as_pointer(), [])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "__errno_location")
        return builder.load(builder.call(fn, []))
    return types.int32(), codegen


@njit(**_JIT)
def udp_send(fd, buf, n):
    """send() buf[:n] on a connected socket, never blocking. Returns the bytes sent or -errno (-EAGAIN: the socket's
    send buffer is full; -ECONNREFUSED: an earlier datagram met a closed port)."""
    if n < 0 or n > buf.shape[0]:
        return -22  # EINVAL: would read past buf
    r = _send(np.int32(fd), buf.ctypes.data, np.int64(n), np.int32(MSG_DONTWAIT))
    return r if r >= 0 else -np.int64(_errno())


@njit(**_JIT)
def udp_recv(fd, buf):
    """recv() one datagram into buf, never blocking. Returns its length, which is more than len(buf) for a datagram
    that did not fit (MSG_TRUNC: only len(buf) bytes kept, and the size check rejects it), or -errno (-EAGAIN:
    nothing there)."""
    r = _recv(np.int32(fd), buf.ctypes.data, np.int64(buf.shape[0]), np.int32(MSG_DONTWAIT | MSG_TRUNC))
    return r if r >= 0 else -np.int64(_errno())


# --- the bench side's unconnected socket: recvfrom / sendto --------------------------------------------------------
# ssize_t recvfrom(int, void *, size_t, int, struct sockaddr *, socklen_t *) and
# ssize_t sendto(int, const void *, size_t, int, const struct sockaddr *, socklen_t). `addr` is a uint8 array: the
# sockaddr_in in bytes 0..15, its socklen_t in 16..19 (worker/bench_serve.py makes and reads it).
SOCKADDR_BYTES = 16


def _addr_io_codegen(name, last_is_pointer):
    def codegen(context, builder, signature, args):
        i8p = ir.IntType(8).as_pointer()
        last = ir.IntType(32).as_pointer() if last_is_pointer else ir.IntType(32)
        fnty = ir.FunctionType(ir.IntType(64), [ir.IntType(32), i8p, ir.IntType(64), ir.IntType(32), i8p, last])
        fn = cgutils.get_or_insert_function(builder.module, fnty, name)
        tail = builder.inttoptr(args[5], last) if last_is_pointer else args[5]
        return builder.call(fn, [args[0], builder.inttoptr(args[1], i8p), args[2], args[3],
                                 builder.inttoptr(args[4], i8p), tail])
    return codegen


@intrinsic
def _recvfrom(typingctx, fd, ptr, n, flags, addr, addrlen_ptr):
    sig = types.int64(types.int32, types.intp, types.int64, types.int32, types.intp, types.intp)
    return sig, _addr_io_codegen("recvfrom", True)


@intrinsic
def _sendto(typingctx, fd, ptr, n, flags, addr, addrlen):
    sig = types.int64(types.int32, types.intp, types.int64, types.int32, types.intp, types.int32)
    return sig, _addr_io_codegen("sendto", False)


@njit(**_JIT)
def udp_recvfrom(fd, buf, addr):
    """recvfrom() one datagram into buf, its sender into addr. It blocks as the socket does (the bench server sets
    SO_RCVTIMEO, so it wakes to look at its watchdog: it does not spin). Returns the length (more than len(buf):
    truncated, MSG_TRUNC) or -errno (-EAGAIN: the receive timeout passed with nothing)."""
    addr[16] = SOCKADDR_BYTES
    addr[17] = addr[18] = addr[19] = 0
    r = _recvfrom(np.int32(fd), buf.ctypes.data, np.int64(buf.shape[0]), np.int32(MSG_TRUNC), addr.ctypes.data,
                  addr.ctypes.data + SOCKADDR_BYTES)
    return r if r >= 0 else -np.int64(_errno())


@njit(**_JIT)
def udp_sendto(fd, buf, n, addr):
    """sendto() buf[:n] to the sockaddr in addr, never blocking. Returns the bytes sent or -errno."""
    if n < 0 or n > buf.shape[0]:
        return -22
    r = _sendto(np.int32(fd), buf.ctypes.data, np.int64(n), np.int32(MSG_DONTWAIT), addr.ctypes.data,
                np.int32(SOCKADDR_BYTES))
    return r if r >= 0 else -np.int64(_errno())


@njit(**_JIT)
def is_request(buf):
    """The first 4 bytes are a tick's or a warm-up's magic (anything else goes to the server's Python side)."""
    magic = _get(buf, 0, 4)
    return magic == _M_SETP or magic == _M_WARM
