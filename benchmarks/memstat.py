"""Process memory figures for the benchmarks (Linux /proc): current and peak RSS, resetting the peak,
giving freed heap back to the OS."""

from __future__ import annotations


def status_kb(field: str) -> int:
    """A /proc/self/status field in kB (VmRSS, VmHWM, RssFile, ...); 0 where unavailable."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0: write 5 to clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def trim_heap() -> None:
    """Give freed heap memory back to the OS (glibc), so a measured peak is not earlier leftovers."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
