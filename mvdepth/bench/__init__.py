"""Benchmarks behind ``tools/benchmark.py``: the model per PE preset (aggregator inference,
training step), multi-view attention, and the data loaders; timing and peak-memory helpers."""
