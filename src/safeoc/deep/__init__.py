"""Safe-PPOC: PPO option-critic with a variance critic (needs the ``deep`` extra)."""
