"""Agent steps per second of the compiled engine (50 trials, FrozenFourRooms), the readable
learner and a minimal Python loop of Algorithm 1, timed in one command.

Run: ``python benchmarks/tabular_speed.py`` (same as ``safeoc bench tabular``). The last line is
JSON: {"engine_steps_per_s": ..., "readable_steps_per_s": ..., "minimal_loop_steps_per_s": ...,
"ratio_to_minimal_loop": ..., "ratio_to_readable": ..., "memory_1000_trials_mib": ...}.
"""

from safeoc.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", "tabular"]))
