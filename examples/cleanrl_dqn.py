"""A shared-parameter DQN over the TwinLoop environment (`twinloop.env`), in the style of CleanRL: one file,
read top to bottom.

Every vehicle decides with one Q-network and feeds one replay buffer. A vehicle's transition runs from one of
its tasks to its next: s is the task's observation, a where it ran, r minus its latency, s' the vehicle's next
task's observation (the ticks in between, without a task, decide nothing: the environment's no-task rule). A
vehicle that leaves the road ends its last transition (done); the scenario's end drops the ones still open.

    python examples/cleanrl_dqn.py --scenario reference --seed 1 --time-scale 0.1

It prints its progress every tenth of the run, then the mean latency of each phase (Table I's mean).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from twinloop.env import TwinLoopEnv
from twinloop.scenario import load_scenario


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description="A shared-parameter DQN over twinloop.env (CleanRL style).")
    p.add_argument("--scenario", default="reference", help="a shipped scenario or a YAML file")
    p.add_argument("--seed", type=int, default=1, help="the run's seed: world, network and exploration")
    p.add_argument("--time-scale", type=float, default=1.0, help="shrink every phase by F (0 < F <= 1)")
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--buffer-size", type=int, default=50_000, help="transitions kept")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--gamma", type=float, default=0.95, help="discount from a task to the next")
    p.add_argument("--start-e", type=float, default=1.0, help="the first epsilon of epsilon-greedy")
    p.add_argument("--end-e", type=float, default=0.05, help="the last epsilon")
    p.add_argument("--exploration-fraction", type=float, default=0.1, help="of the run, to reach end-e")
    p.add_argument("--learning-starts", type=int, default=1000, help="transitions before the first update")
    p.add_argument("--target-network-frequency", type=int, default=100, help="ticks between target updates")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    return p.parse_args()


class QNetwork(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int) -> None:
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs_dim, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, n_actions)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class ReplayBuffer:
    """A ring of (s, a, r, s', done), sampled uniformly."""

    def __init__(self, size: int, obs_dim: int, rng: np.random.Generator) -> None:
        self.obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((size, obs_dim), dtype=np.float32)
        self.actions = np.zeros(size, dtype=np.int64)
        self.rewards = np.zeros(size, dtype=np.float32)
        self.dones = np.zeros(size, dtype=np.float32)
        self.size, self.pos, self.full, self.rng = size, 0, False, rng

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, done: bool) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.dones[i] = next_obs, done
        self.pos = (i + 1) % self.size
        self.full = self.full or self.pos == 0

    def sample(self, n: int) -> tuple[torch.Tensor, ...]:
        idx = self.rng.integers(len(self), size=n)
        arrays = (self.obs, self.actions, self.rewards, self.next_obs, self.dones)
        return tuple(torch.from_numpy(a[idx]) for a in arrays)


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def main() -> None:
    args = parse_args()
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    sc = load_scenario(args.scenario).scaled(args.time_scale)
    env = TwinLoopEnv(sc)
    some_vehicle = env.possible_agents[0]  # every vehicle has the same spaces
    obs_dim, n_actions = env.observation_space(some_vehicle).shape[0], env.action_space(some_vehicle).n
    q_network = QNetwork(obs_dim, n_actions)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)
    target_network = QNetwork(obs_dim, n_actions)
    target_network.load_state_dict(q_network.state_dict())
    rb = ReplayBuffer(args.buffer_size, obs_dim, rng)
    ticks = round(sc.duration_s / sc.step_s)
    report_every = max(1, ticks // 10)

    start_time = time.time()
    obs, infos = env.reset(seed=args.seed)
    open_transitions: dict[str, tuple] = {}  # vehicle -> (s, a, r) of its last task, until its next task's s'
    tick = 0
    while env.agents:
        # ALGO LOGIC: vehicles with a task this tick close their last transition, then act epsilon-greedily
        deciding = [vid for vid in env.agents if infos[vid]["has_task"]]
        for vid in deciding:
            if vid in open_transitions:
                rb.add(*open_transitions.pop(vid), obs[vid], False)
        epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_fraction * ticks, tick)
        actions = {}
        if deciding:
            states = torch.from_numpy(np.stack([obs[vid] for vid in deciding]))
            with torch.no_grad():
                greedy = q_network(states).argmax(dim=1).numpy()
            explore = rng.random(len(deciding)) < epsilon
            chosen = np.where(explore, rng.integers(n_actions, size=len(deciding)), greedy)
            actions = dict(zip(deciding, chosen.tolist(), strict=True))

        # one tick of the world: every task decided above runs, and its reward is minus its latency
        next_obs, rewards, terminations, truncations, infos = env.step(actions)
        for vid, action in actions.items():
            open_transitions[vid] = (obs[vid], action, rewards[vid])
        for vid, left in terminations.items():
            if left and vid in open_transitions:  # it left the road: its last task ends its episode
                rb.add(*open_transitions.pop(vid), next_obs[vid], True)
        obs = next_obs
        tick += 1

        # ALGO LOGIC: training, one gradient step per tick
        if len(rb) >= args.learning_starts:
            s, a, r, s2, done = rb.sample(args.batch_size)
            with torch.no_grad():
                td_target = r + args.gamma * target_network(s2).max(dim=1).values * (1 - done)
            old_val = q_network(s).gather(1, a[:, None]).squeeze(1)
            loss = F.smooth_l1_loss(old_val, td_target)  # latencies reach minutes: Huber bounds the steps
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if tick % args.target_network_frequency == 0:
                target_network.load_state_dict(q_network.state_dict())

        if tick % report_every == 0:
            recent = np.mean([r.latency_s for r in env.records[-1000:]])
            progress = f"t {tick * sc.step_s:.0f}/{sc.duration_s:.0f} s  epsilon {epsilon:.2f}"
            print(f"{progress}  tasks {len(env.records)}  mean of the last 1000 {recent:.2f} s", flush=True)

    print(f"{sc.name}, seed {args.seed}: {len(env.records)} tasks in {time.time() - start_time:.1f} s wall")
    for index, phase in enumerate(sc.phases):
        latencies = [r.latency_s for r in env.records if r.phase == index]
        print(f"{phase.name:<8} mean {np.mean(latencies):7.2f} s  (n {len(latencies)})")
    env.close()


if __name__ == "__main__":
    main()
