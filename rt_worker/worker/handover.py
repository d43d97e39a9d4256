"""A set of signal values handed from a Python thread to a compiled loop whole, never torn: a seqlock.

The service thread (python-can, the GIL) decodes a CAN frame into its own copy, then publishes it: the count
goes odd, the values are written, the count goes even. The compiled loop, once a tick, copies the values if the
count is even and new, and keeps the copy only if the count did not move while it copied (x86 keeps stores in
order; the loop's opaque clock and socket calls keep the compiler from caching the count). Used by the worker's
loop for the remote TCU's frames (worker/paced.py) and by the bench server's loop for the ECU's
(worker/bench_serve.py).
"""

from __future__ import annotations

import numpy as np

from rt_worker.jit import helper

SEQ, SEEN = 0, 1   # slots of the int64 `seq` array: the publisher's count, the count the loop last took


def make(values) -> tuple[np.ndarray, np.ndarray]:
    """(seq, slots): slots[0] the published values (starting as `values`), slots[1] the loop's scratch copy."""
    return np.zeros(2, dtype=np.int64), np.array([values, values], dtype=np.float64)


def publish(seq: np.ndarray, slots: np.ndarray, values) -> None:
    """Python side: make `values` the set the loop takes next."""
    seq[SEQ] += 1
    slots[0] = values
    seq[SEQ] += 1


@helper
def take(seq, slots, dst):
    """Compiled side: copy the latest whole set into dst if there is a new one; True if it did."""
    n = seq[SEQ]
    if n == seq[SEEN] or n % 2 == 1:
        return False
    for i in range(dst.shape[0]):
        slots[1, i] = slots[0, i]
    if seq[SEQ] != n:
        return False
    for i in range(dst.shape[0]):
        dst[i] = slots[1, i]
    seq[SEEN] = n
    return True
