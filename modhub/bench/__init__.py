"""Sweeps (local pool or Ray), the paper's tables and speed benchmarks."""
