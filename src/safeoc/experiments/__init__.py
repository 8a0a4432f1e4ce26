"""The paper's experiments and the benchmarks, as functions the CLI calls."""
