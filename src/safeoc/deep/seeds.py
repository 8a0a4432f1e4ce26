"""Many seeds of one setting in one process: S independent Safe-PPOC agents, one per seed,
trained in lockstep, their eager minibatch updates one update over a leading seed axis
(``fused.SeedAxisUpdate``).

Each agent is an ordinary ``SafePPOC`` of its seed: its own network, Adam state, normalisers,
option state, episode bookkeeping, generators and environments, built as a separate run of that
seed builds them, so its first rollout is a separate run's first rollout bit for bit. Eagerly,
what is shared is the update: every minibatch of every seed is one call (one gradient by
``torch.func.vmap`` over the seeds, one Adam step on the (S, n) parameters), so the per-operation
cost of the small networks' update is paid once per batch instead of once per seed; the updates
match a separate run's to float tolerance (batched matrix products may round differently).
Compiled (either compiler), each agent runs its own compiled update, as its separate run does,
so its numbers are that run's bit for bit: measured, that is faster than one compiled graph over
the seed axis. Seeds never mix.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch

from safeoc.deep.config import PPOCConfig
from safeoc.deep.fused import SeedAxisUpdate
from safeoc.deep.ppoc import TERM_NAMES, Rollout, SafePPOC


def parse_seeds(text: str) -> tuple[int, ...]:
    """Seeds from ``0-9`` (a range, both ends in), ``0,3,7`` or a mix (``0-3,8``): distinct
    non-negative integers in the order given; ``ValueError`` naming the bad part otherwise."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        first, dash, last = part.partition("-")
        try:
            values = range(int(first), int(last) + 1) if dash else [int(part)]
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range a-b") from None
        if (dash and int(last) < int(first)) or int(first) < 0:
            raise ValueError(f"--seeds: {part!r} is not a range of seeds >= 0")
        seeds.extend(values)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r} names a seed twice")
    return tuple(seeds)


class SeedBatch:
    """S agents of one setting, one per seed, trained in lockstep: ``collect`` runs each
    agent's rollout, ``learn`` updates them all with one seed-axis update per minibatch."""

    def __init__(self, cfg: PPOCConfig, seeds: Sequence[int]) -> None:
        if not seeds:
            raise ValueError("a seed batch needs at least one seed")
        self.cfg = cfg
        self.seeds = tuple(seeds)
        self.agents = [SafePPOC(replace(cfg, seed=seed)) for seed in self.seeds]
        # The seed axis where the update is eager and there are seeds to share it; otherwise
        # each agent learns as its separate run does (benchmarks/RESULTS.md: compiled, the
        # seeds' own updates beat a compiled seed-axis graph; vmap of one seed costs ~3x).
        eager_axis = len(self.agents) > 1 and not cfg.compiled
        self.update = SeedAxisUpdate([a.fused for a in self.agents]) if eager_axis else None

    def collect(self) -> list[Rollout]:
        """One rollout of every agent (each its own environments and generators)."""
        return [agent.collect() for agent in self.agents]

    def learn(self, rollouts: list[Rollout]) -> list[dict[str, float]]:
        """``SafePPOC.learn`` for every seed at once: per seed its own advantages, learning
        rate (the same schedule) and minibatch permutations; per minibatch one update of all
        seeds. Returns each seed's logged values, as its own ``learn`` would."""
        cfg, agents = self.cfg, self.agents
        if self.update is None:
            return [a.learn(ro) for a, ro in zip(agents, rollouts, strict=True)]
        prepared = [a.prepare_update(ro) for a, ro in zip(agents, rollouts, strict=True)]
        lr = prepared[0][2]
        size = cfg.batch_size // cfg.n_minibatches
        self.update.read()
        tables = self.update.pack([data for _, data, _ in prepared])
        seeds = torch.arange(len(agents))[:, None]
        sums = torch.zeros(len(agents), len(TERM_NAMES))
        for _ in range(cfg.n_epochs):
            orders = torch.stack([a.epoch_order() for a in agents])
            # (minibatch, seed, row, column): each minibatch one dense (S, rows, columns) block
            shuffled = tables[seeds, orders].unflatten(1, (-1, size)).transpose(0, 1).contiguous()
            for minibatch in shuffled:
                sums += self.update(minibatch, lr)
        self.update.write()
        return [
            a.finish_update(ro, extra, sums[s])
            for s, (a, ro, (extra, _, _)) in enumerate(zip(agents, rollouts, prepared, strict=True))
        ]

    def close(self) -> None:
        for agent in self.agents:
            agent.envs.close()
