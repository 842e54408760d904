"""Releasing the file pages under a tensor mapped from a checkpoint (torch.load(mmap=True)).

Every loader that copies a mapped checkpoint into the model's own memory (the video model's weights,
the estimator's backbones) releases each source tensor once copied, so the resident set stays at the
model plus one tensor instead of growing by every page of the file read so far.
"""

from __future__ import annotations

import ctypes
import mmap
import sys

from torch import Tensor

_MADV_DONTNEED = 4
_libc = None


def release_pages(t: Tensor) -> None:
    """Drop the whole pages under ``t``'s storage from this process's resident set.

    Only for storages that are views of a file mapping (torch.load(mmap=True)) which nothing
    writes: the pages stay in the file and would be read again if touched. Converting a mapped
    checkpoint tensor by tensor and releasing each source keeps the resident set at the model plus
    one tensor, instead of the model plus every page of the file read so far. No-op off Linux."""
    global _libc
    if t.device.type != "cpu" or not sys.platform.startswith("linux"):
        return
    st = t.untyped_storage()
    start, end = st.data_ptr(), st.data_ptr() + st.nbytes()
    page = mmap.PAGESIZE
    a, b = -(-start // page) * page, end // page * page
    if b <= a:
        return
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
        _libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    _libc.madvise(a, b - a, _MADV_DONTNEED)
