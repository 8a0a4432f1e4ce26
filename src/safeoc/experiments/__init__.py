"""The paper's experiments and the benchmarks, as functions the CLI calls."""

# The compiled update that every deep experiment preset names in its sweep files: the path its
# committed runs were trained with, so that a relaunch reproduces them bit for bit whatever
# ``PPOCConfig.compiler``'s default is (the two compilers differ in the last bits).
PRESET_COMPILER = "torch"
