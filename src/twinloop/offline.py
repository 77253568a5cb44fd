"""What an Offline run deploys: the final agents of an Online run of another seed, frozen.

A vehicle's tasks and mobility do not depend on the actions taken, so the Online run of the same seed trains each
agent on exactly the trajectory an Offline run of that seed would be evaluated on: an in-sample evaluation. An
Offline run of seed s therefore deploys the agents of the Online run of seed s + 1 (`source_seed`); vehicle ids
are the same across seeds (`veh0000`, ... in order of arrival), their routes and tasks are not.

Four variants (docs/model.md, "Offline"), by `MethodSpec.offline`:

* `paired` (`offline`): every agent acts at tau_min (the experiment's temperature override) and never learns;
* `warmup` (`offline-warmup`): as `paired`, with the agents as they were at the end of the source run's warm-up
  (its first phase), before any shift of the world: the Online run leaves them in `online_checkpoint(...,
  warmup=True)`;
* `learning` (`offline-learning`): the final agents as a warm start: they learn on, each at its own temperature;
* `reference` (`offline-reference`): as the reference code behaved (../shared/reference/MODEL.md 5.8): its
  temperature is not part of what it loads, so every agent is back at tau_start (its policy's `explore_again`),
  and with no gradient step it stays there; a vehicle id the checkpoint does not hold gets a clone of a randomly
  chosen agent of it.

`offline-from-<scenario>` is `paired` with source runs on another scenario (`MethodSpec.trained_on`): weights trained
in another world. In every variant but `reference` a vehicle id the checkpoint does not hold starts a fresh agent.

Torch-free, so that the PT (which presets agents for the services engine) uses this same rule.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twinloop.checkpoint import load_agents
from twinloop.world import STREAM_MENTOR, stream_seed


def source_seed(seed: int) -> int:
    """The seed of the Online run whose agents an Offline run of `seed` deploys: never its own."""
    return seed + 1


FROZEN = ("paired", "warmup")  # the variants whose agents act at tau_min and never learn


def online_checkpoint(folder: Path, seed: int, warmup: bool = False) -> Path:
    """Where the Online run of `seed` leaves every vehicle's last agent; `warmup`: every agent seen in the
    warm-up, as it was at the warm-up's end."""
    return Path(folder) / f"online-seed{seed}{'-warmup' if warmup else ''}.msgpack"


@dataclass(frozen=True)
class OfflineAgents:
    """The agents one Offline run deploys, per vehicle as it joins."""

    agents: dict[str, dict]  # vid -> agent state, from the source seed's checkpoint
    seed: int  # the Offline run's own seed: it draws the reference variant's clones
    reference: bool
    explore_again: Callable[[dict], dict]  # the reference variant's loaded state (PolicyClass.explore_again)

    @classmethod
    def load(cls, folder: Path, seed: int, variant: str, explore_again: Callable[[dict], dict]) -> OfflineAgents:
        """The agents variant `variant` (MethodSpec.offline) of seed `seed` deploys, from `folder`."""
        agents, _ = load_agents(online_checkpoint(folder, source_seed(seed), warmup=variant == "warmup"))
        return cls(agents, seed, variant == "reference", explore_again)

    def state_for(self, vid: str, number: int) -> dict | None:
        """The state vehicle `vid` (arrival number `number`) starts from; None: a fresh agent."""
        state = self.agents.get(vid)
        if not self.reference:
            return state
        if state is None and self.agents:
            ids = sorted(self.agents)
            state = self.agents[ids[int(np.random.default_rng(stream_seed(self.seed, STREAM_MENTOR, number))
                                        .integers(len(ids)))]]
        return None if state is None else self.explore_again(state)
