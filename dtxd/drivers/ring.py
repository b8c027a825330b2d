"""A ring buffer of a stream's newest float32 samples, addressed by stream index."""

from __future__ import annotations

import numpy as np


class SampleRing:
    """The newest `size` samples of a stream; sample i is the i-th ever written."""

    def __init__(self, size: int) -> None:
        """An empty ring of `size` samples."""
        self._buf = np.zeros(size, dtype=np.float32)
        self.end = 0  # stream index of the next sample written

    @property
    def size(self) -> int:
        """How many samples the ring holds."""
        return self._buf.size

    @property
    def oldest(self) -> int:
        """Stream index of the oldest sample still held."""
        return max(0, self.end - self._buf.size)

    def write(self, x: np.ndarray) -> int:
        """Append samples `x`; returns the stream index of the first."""
        first = self.end
        self.end += x.size
        size = self._buf.size
        if x.size > size:
            x = x[-size:]
        start = (self.end - x.size) % size
        head = min(x.size, size - start)
        self._buf[start : start + head] = x[:head]
        self._buf[: x.size - head] = x[head:]
        return first

    def read(self, first: int, n: int) -> tuple[np.ndarray, int]:
        """A copy of samples [first, first + n), ending at or before `end`, and how many lead it as zeros.

        Samples before the stream began or already overwritten read as zeros.
        """
        out = np.zeros(n, dtype=np.float32)
        lo = max(first, self.oldest)
        hi = first + n
        if lo < hi:
            size = self._buf.size
            start, stop = lo % size, hi % size
            if start < stop:
                out[lo - first :] = self._buf[start:stop]
            else:
                out[lo - first : lo - first + size - start] = self._buf[start:]
                out[lo - first + size - start :] = self._buf[:stop]
        return out, min(n, lo - first)
