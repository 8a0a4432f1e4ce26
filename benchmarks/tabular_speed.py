"""Agent steps per second of the compiled engine (50 trials, FrozenFourRooms) vs a plain loop.

Run: ``python benchmarks/tabular_speed.py`` (same as ``safeoc bench tabular``). The last line is
JSON: {"engine_steps_per_s": ..., "plain_steps_per_s": ..., "ratio": ...}.
"""

from safeoc.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", "tabular"]))
