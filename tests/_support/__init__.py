"""Helpers shared by the tests and the benchmarks (synthetic fixtures, fakes, the ComfyUI harness),
imported as `tests._support.<module>`."""
