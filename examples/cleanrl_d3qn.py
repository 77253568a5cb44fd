"""The paper's D3QN as the Online method runs it, over the TwinLoop environment (`twinloop.env`), in the style
of CleanRL: one file, read top to bottom, plain torch (autograd, torch.optim.Adam).

One independent agent per vehicle: its own online and target networks, Adam, replay buffer, Boltzmann
temperature and numpy random stream, nothing shared. The architecture and every hyper-parameter come from the
scenario's `agent:` section (`sc.agent`, docs/model.md "D3QN"), so the example follows the scenario:

* network: S -> hidden SiLU -> LayerNorm -> hidden SiLU; V: hidden -> head_hidden SiLU -> 1; A: hidden ->
  head_hidden SiLU -> n_actions; Q = V + A - mean(A); orthogonal init (gain init_gain), zero biases;
* a vehicle's transition: s its task's observation, a where it ran, r minus its latency (returned by the step
  that runs the task), s' = s with the task's own cycles added to the chosen queue (the project's s',
  `observation.next_observations`); done is never set;
* one gradient step per completed task once the vehicle's buffer holds learning_starts transitions: a batch
  drawn uniformly without replacement, Double-DQN target r + gamma * Q_target(s', argmax Q_online(s')),
  smooth-L1 loss, global grad-norm clip, Adam with coupled L2 weight decay, soft target update (target_tau),
  then the temperature times temperature_decay while above temperature_min;
* acting: Boltzmann, p(a) ~ exp((Q(a) - max Q) / temperature), an inverse-CDF draw from the agent's stream.

Seeded as the project seeds a vehicle's agent (engine.Engine._agent_joins): vehicle vehNNNN of run s gets
stream_seed(s, STREAM_AGENT, NNNN) for its network init (a torch generator, weights drawn in the project's
order) and its numpy stream (action draws, then batch draws). Same algorithm as the project's batched
`AgentPool`, not the same kernels: the two round differently, so their runs agree task for task for a while
and then drift apart (seed 1 of the reference: the first 9791 of 25498 tasks). Over seeds 1-10 of the full
reference its phase means land inside Online's 95 % intervals (README.md, "Use it as an environment").

    python examples/cleanrl_d3qn.py --scenario reference --seed 1 --time-scale 0.1
    python examples/cleanrl_d3qn.py --seeds 1-10  # each in turn, then mean ± 95 % t half-width per phase

It prints its progress every tenth of a run, then each phase's mean latency (Table I's mean); it writes
nothing unless --out names a CSV file (one row per seed and phase).
"""
from __future__ import annotations

import argparse
import csv
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from twinloop.env import TwinLoopEnv
from twinloop.observation import next_observations
from twinloop.report import ci95_half_width
from twinloop.scenario import AgentConfig, load_scenario
from twinloop.world import STREAM_AGENT, stream_seed


def parse_seeds(text: str) -> list[int]:
    """'1-10' or '1,3,5' (or a mix: '1-3,7')."""
    seeds: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        seeds += list(range(int(first), int(last or first) + 1))
    return seeds


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description="The paper's D3QN, one agent per vehicle, over twinloop.env.")
    p.add_argument("--scenario", default="reference", help="a shipped scenario or a YAML file")
    p.add_argument("--seed", type=int, default=1, help="the run's seed: world, every agent's init and stream")
    p.add_argument("--seeds", type=parse_seeds, default=None,
                   help="several seeds in turn, e.g. 1-10 or 1,4,7 (overrides --seed)")
    p.add_argument("--time-scale", type=float, default=1.0, help="shrink every phase by F (0 < F <= 1)")
    p.add_argument("--out", default=None, help="a CSV file for the per-seed phase means (else no file)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (tiny matmuls: one is fastest)")
    return p.parse_args()


class DuelingQNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, cfg: AgentConfig) -> None:
        super().__init__()
        h, hh = cfg.hidden, cfg.head_hidden
        self.trunk1, self.norm, self.trunk2 = nn.Linear(obs_dim, h), nn.LayerNorm(h), nn.Linear(h, h)
        self.value1, self.value2 = nn.Linear(h, hh), nn.Linear(hh, 1)
        self.adv1, self.adv2 = nn.Linear(h, hh), nn.Linear(hh, n_actions)

    def init_weights(self, gain: float, generator: torch.Generator) -> None:
        """Orthogonal weights drawn in the project's order (twinloop.layout), zero biases, LayerNorm 1, 0."""
        for layer in (self.trunk1, self.trunk2, self.value1, self.value2, self.adv1, self.adv2):
            nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.trunk2(self.norm(F.silu(self.trunk1(x)))))
        value = self.value2(F.silu(self.value1(h)))
        advantage = self.adv2(F.silu(self.adv1(h)))
        return value + advantage - advantage.mean(dim=-1, keepdim=True)


class ReplayBuffer:
    """A ring of (s, a, r, s'), sampled uniformly without replacement."""

    def __init__(self, size: int, obs_dim: int) -> None:
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros(size, dtype=np.int64)
        self.rewards = np.zeros(size, dtype=np.float32)
        self.size, self.pos, self.n = size, 0, 0

    def __len__(self) -> int:
        return self.n

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i], self.next_obs[i] = obs, action, reward, next_obs
        self.pos, self.n = (i + 1) % self.size, min(self.n + 1, self.size)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.choice(self.n, n, replace=False)
        return tuple(torch.from_numpy(a[idx]) for a in (self.obs, self.actions, self.rewards, self.next_obs))


@dataclass
class Agent:
    """One vehicle's learner; nothing in it is shared with another vehicle's."""

    q_network: DuelingQNetwork
    target_network: DuelingQNetwork
    optimizer: torch.optim.Adam
    rb: ReplayBuffer
    rng: np.random.Generator
    temperature: float


def make_agent(seed: int, obs_dim: int, n_actions: int, cfg: AgentConfig) -> Agent:
    q_network = DuelingQNetwork(obs_dim, n_actions, cfg)
    q_network.init_weights(cfg.init_gain, torch.Generator().manual_seed(seed))
    target_network = DuelingQNetwork(obs_dim, n_actions, cfg)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=cfg.lr, betas=cfg.adam_betas, eps=cfg.adam_eps,
                                 weight_decay=cfg.weight_decay)  # coupled L2, as the project's
    return Agent(q_network, target_network, optimizer, ReplayBuffer(cfg.buffer_size, obs_dim),
                 np.random.default_rng(seed), cfg.temperature_start)


def boltzmann_action(agent: Agent, obs: np.ndarray) -> int:
    with torch.no_grad():
        q = agent.q_network(torch.from_numpy(obs)[None])[0].double().numpy()
    p = np.exp((q - q.max()) / agent.temperature)
    p /= p.sum()
    return min(int(np.searchsorted(np.cumsum(p), agent.rng.random())), len(p) - 1)  # inverse-CDF draw


def train_step(agent: Agent, cfg: AgentConfig) -> float:
    s, a, r, s2 = agent.rb.sample(cfg.batch_size, agent.rng)
    with torch.no_grad():  # Double DQN: the online network picks a', the target network values it; no done
        a_star = agent.q_network(s2).argmax(dim=1, keepdim=True)
        td_target = r + cfg.gamma * agent.target_network(s2).gather(1, a_star).squeeze(1)
    old_val = agent.q_network(s).gather(1, a[:, None]).squeeze(1)
    loss = F.smooth_l1_loss(old_val, td_target)
    agent.optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(agent.q_network.parameters(), cfg.grad_clip_norm)
    agent.optimizer.step()
    with torch.no_grad():  # soft target update after every gradient step
        online_params = agent.q_network.parameters()
        for target, online in zip(agent.target_network.parameters(), online_params, strict=True):
            target.lerp_(online, cfg.target_tau)
    if agent.temperature > cfg.temperature_min:  # cools per gradient step while above its floor
        agent.temperature *= cfg.temperature_decay
    return loss.item()


def run(env: TwinLoopEnv, seed: int) -> tuple[dict[str, tuple[float, int]], float]:
    """One episode of seed `seed`; returns each phase's (mean latency, tasks) and the wall time."""
    sc = env.scenario
    cfg = sc.agent
    some_vehicle = env.possible_agents[0]  # every vehicle has the same spaces
    obs_dim, n_actions = env.observation_space(some_vehicle).shape[0], env.action_space(some_vehicle).n
    ticks = round(sc.duration_s / sc.step_s)
    report_every = max(1, ticks // 10)
    agents: dict[str, Agent] = {}

    start_time = time.time()
    obs, infos = env.reset(seed=seed)
    tick = 0
    while env.agents:
        # a vehicle that joined gets a cold agent, seeded as the project seeds vehicle vehNNNN's agent
        for vid in env.agents:
            if vid not in agents:
                agent_seed = stream_seed(seed, STREAM_AGENT, int(vid[3:]))
                agents[vid] = make_agent(agent_seed, obs_dim, n_actions, cfg)

        # ALGO LOGIC: every vehicle with a task acts on its own network at its own temperature
        deciding = [vid for vid in env.agents if infos[vid]["has_task"]]
        actions = {vid: boltzmann_action(agents[vid], obs[vid]) for vid in deciding}

        # one tick of the world: the tasks decided above run, each reward is minus its task's latency
        n_records = len(env.records)
        next_obs, rewards, terminations, truncations, infos = env.step(actions)

        # ALGO LOGIC: each task's transition (s, a, -latency, s'), then one gradient step for each of
        # their agents whose buffer is ready. s' is the project's: s with the task's cycles on the queue it
        # chose (the tick's records give the task's exact demand; s' needs nothing else: decision time's s')
        finished = env.records[n_records:]
        if finished:
            vids = [rec.vehicle for rec in finished]
            states = np.stack([obs[vid] for vid in vids])
            chosen = np.array([actions[vid] for vid in vids])
            demand = np.array([rec.demand_cycles for rec in finished])
            next_states = next_observations(cfg, states, chosen, demand)
            for vid, s, a, s2 in zip(vids, states, chosen, next_states, strict=True):
                agents[vid].rb.add(s, int(a), rewards[vid], s2)
            for vid in vids:
                if len(agents[vid].rb) >= cfg.learning_starts:
                    train_step(agents[vid], cfg)
        for vid, left in terminations.items():
            if left:  # it left the road, and its agent with it
                del agents[vid]
        obs = next_obs
        tick += 1

        if tick % report_every == 0 and env.records:
            recent = np.mean([r.latency_s for r in env.records[-1000:]])
            temperature = np.mean([a.temperature for a in agents.values()]) if agents else float("nan")
            progress = f"t {tick * sc.step_s:.0f}/{sc.duration_s:.0f} s  mean temperature {temperature:.2f}"
            print(f"{progress}  tasks {len(env.records)}  mean of the last 1000 {recent:.2f} s", flush=True)

    wall = time.time() - start_time
    means = {}
    for index, phase in enumerate(sc.phases):
        latencies = [r.latency_s for r in env.records if r.phase == index]
        means[phase.name] = (float(np.mean(latencies)) if latencies else float("nan"), len(latencies))
    return means, wall


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario).scaled(args.time_scale)
    if sc.vehicles.newcomer_init != "cold":
        raise SystemExit(f"{sc.name}: vehicles.newcomer_init {sc.vehicles.newcomer_init!r}: this example "
                         "starts every agent cold (the reference's setting)")
    env = TwinLoopEnv(sc)
    seeds = args.seeds or [args.seed]
    per_seed: dict[int, dict[str, tuple[float, int]]] = {}
    for seed in seeds:
        means, wall = run(env, seed)
        per_seed[seed] = means
        print(f"{sc.name}, seed {seed}: {sum(n for _, n in means.values())} tasks in {wall:.1f} s wall")
        for name, (mean, n) in means.items():
            print(f"{name:<8} mean {mean:7.2f} s  (n {n})", flush=True)
    env.close()

    if len(seeds) > 1:
        print(f"{sc.name}, {len(seeds)} seeds {seeds}: mean over seeds ± 95 % Student-t half-width")
        for phase in sc.phases:
            values = np.array([per_seed[seed][phase.name][0] for seed in seeds])
            print(f"{phase.name:<8} mean {values.mean():7.2f} ± {ci95_half_width(values):.2f} s")
    if args.out:
        with open(args.out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["seed", "phase", "mean_latency_s", "tasks"])
            for seed, means in per_seed.items():
                writer.writerows([seed, name, f"{mean:.6f}", n] for name, (mean, n) in means.items())


if __name__ == "__main__":
    main()
