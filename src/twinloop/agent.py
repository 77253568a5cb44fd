"""The one implementation of the D3QN agent: independent per-vehicle agents, batched across vehicles.

Each vehicle has its own networks, Adam state, replay buffer, temperature and random stream; nothing is
shared. For speed the pool stores every agent's parameters as one row of a flat [agents, P] tensor, so
the agents that act or learn in the same tick do so in one batched torch call (torch.baddbmm over the
agent axis). The maths per agent is exactly the single-agent algorithm (docs/model.md, "D3QN"):

* network: 52 -> 256 SiLU -> LayerNorm -> 256 SiLU; V: 256 -> 64 SiLU -> 1; A: 256 -> 64 SiLU -> 17;
  Q = V + A - mean(A); orthogonal init (gain sqrt 2), zero biases;
* target: Double DQN, y = r + gamma * Q_target(s', argmax_a Q_online(s', a)) (done is never set);
* loss: smooth-L1, per-agent global grad-norm clip, Adam with L2 weight decay (torch.optim.Adam maths);
* soft target update after every gradient step; temperature *= decay after every gradient step
  while above its floor;
* Boltzmann action selection p(a) ~ exp((Q(a) - max Q) / tau).

The same learning step written plainly, top to bottom, with autograd and torch.optim.Adam (CleanRL style), is
the reference this pool is tested against: tests/core/test_agent.py::test_fused_update_matches_torch_adam.

An agent's full state exports to plain numpy arrays (`AgentState`) and imports back atomically: that
dict is what travels as a msgpack blob and what checkpoints hold.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from twinloop.layout import Layout
from twinloop.observation import Observations
from twinloop.policies import AgentState, check_d3qn_state, generator_of
from twinloop.scenario import AgentConfig
from twinloop.world import Stream, export_stream

# A D3QN agent's state: {"arch", "online", "target", "adam_m", "adam_v", "adam_step", "replay", "replay_ptr",
# "temperature", "updates"}


def forward(layout: Layout, params: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Q-values for a batch of agents: params [n, P] (flat rows), x [n, B, S] -> [n, B, A]. Differentiable
    (autograd); the pool itself uses `_forward` on cached views plus the hand-written `_backward`."""
    return _forward(param_views(layout, params), x)[0]


def param_views(layout: Layout, params: torch.Tensor) -> dict[str, torch.Tensor]:
    """Named [n, *shape] views (no copies) of flat parameter rows [n, P]; biases as [n, 1, out] so they
    broadcast over the batch axis."""
    n = params.shape[0]
    out = {}
    for name, (a, b) in layout.offsets.items():
        shape = layout.shapes[name]
        out[name] = params[:, a:b].view(n, *shape) if len(shape) == 2 else params[:, a:b].view(n, 1, shape[0])
    return out


def _forward(t: dict[str, torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, tuple]:
    """Q [n, B, A] from named views `t`, plus the activations `_backward` needs."""
    z1 = torch.baddbmm(t["trunk1.b"], x, t["trunk1.w"])
    h1 = F.silu(z1)
    # LayerNorm without affine (same kernel as F.layer_norm), keeping mean/rstd for the backward
    xhat, mu, rstd = torch.native_layer_norm(h1, [h1.shape[-1]], None, None, 1e-5)
    h2 = xhat * t["norm.w"] + t["norm.b"]
    z2 = torch.baddbmm(t["trunk2.b"], h2, t["trunk2.w"])
    h3 = F.silu(z2)
    zv = torch.baddbmm(t["value1.b"], h3, t["value1.w"])
    hv = F.silu(zv)
    # V = hv @ w + b one agent at a time: a batched N=1 matmul takes an MKL path whose rounding depends on
    # how many agents are in the batch, and an agent's result must not depend on who learns alongside it
    w2, b2 = t["value2.w"].split(1), t["value2.b"].split(1)
    value = torch.cat([torch.baddbmm(b, h, w) for h, w, b in zip(hv.split(1), w2, b2, strict=False)])
    za = torch.baddbmm(t["adv1.b"], h3, t["adv1.w"])
    ha = F.silu(za)
    adv = torch.baddbmm(t["adv2.b"], ha, t["adv2.w"])
    q = value + adv - adv.mean(dim=-1, keepdim=True)
    return q, (x, z1, h1, xhat, mu, rstd, h2, z2, h3, zv, hv, za, ha)


def _backward(t: dict[str, torch.Tensor], g: dict[str, torch.Tensor], saved: tuple, dq: torch.Tensor) -> None:
    """Gradient of sum(Q * dq) w.r.t. every parameter, written straight into the gradient row views `g`
    (the reverse of `_forward`, op by op, as autograd would compute it; no autograd graph, no concatenation)."""
    x, z1, h1, xhat, mu, rstd, h2, z2, h3, zv, hv, za, ha = saved
    silu_bwd, T = torch.ops.aten.silu_backward, lambda m: m.transpose(1, 2)
    # dueling combine Q = V + A - mean(A)
    dv = dq.sum(dim=-1, keepdim=True)
    da = dq - dv / dq.shape[-1]
    # value head
    for h, d, gw in zip(hv.split(1), dv.split(1), g["value2.w"].split(1), strict=False):  # per agent: no N=1 bmm (see _forward)
        torch.bmm(T(h), d, out=gw)
    torch.sum(dv, dim=1, keepdim=True, out=g["value2.b"])
    dzv = silu_bwd(dv * T(t["value2.w"]), zv)
    torch.bmm(T(h3), dzv, out=g["value1.w"])
    torch.sum(dzv, dim=1, keepdim=True, out=g["value1.b"])
    # advantage head
    torch.bmm(T(ha), da, out=g["adv2.w"])
    torch.sum(da, dim=1, keepdim=True, out=g["adv2.b"])
    dza = silu_bwd(torch.bmm(da, T(t["adv2.w"])), za)
    torch.bmm(T(h3), dza, out=g["adv1.w"])
    torch.sum(dza, dim=1, keepdim=True, out=g["adv1.b"])
    # trunk: both heads feed h3
    dz2 = silu_bwd(torch.baddbmm(torch.bmm(dzv, T(t["value1.w"])), dza, T(t["adv1.w"])), z2)
    torch.bmm(T(h2), dz2, out=g["trunk2.w"])
    torch.sum(dz2, dim=1, keepdim=True, out=g["trunk2.b"])
    dh2 = torch.bmm(dz2, T(t["trunk2.w"]))
    torch.sum(dh2 * xhat, dim=1, keepdim=True, out=g["norm.w"])
    torch.sum(dh2, dim=1, keepdim=True, out=g["norm.b"])
    # (the LayerNorm backward kernel assumes contiguous mean/rstd)
    dh1 = torch.ops.aten.native_layer_norm_backward(dh2 * t["norm.w"], h1, [h1.shape[-1]], mu.contiguous(),
                                                    rstd.contiguous(), None, None, [True, False, False])[0]
    dz1 = silu_bwd(dh1, z1)
    torch.bmm(T(x), dz1, out=g["trunk1.w"])
    torch.sum(dz1, dim=1, keepdim=True, out=g["trunk1.b"])


def init_params(layout: Layout, gain: float, seed: int) -> torch.Tensor:
    """One agent's initial flat parameters: orthogonal weights (torch's [out, in] convention), zero biases,
    LayerNorm weight 1."""
    gen = torch.Generator().manual_seed(seed)
    flat = torch.zeros(layout.size)
    for name, (a, b) in layout.offsets.items():
        shape = layout.shapes[name]
        if name == "norm.w":
            flat[a:b] = 1.0
        elif name.endswith(".w"):
            w = torch.empty(shape[1], shape[0])
            torch.nn.init.orthogonal_(w, gain=gain, generator=gen)
            flat[a:b] = w.t().reshape(-1)
    return flat


def boltzmann_probabilities(q: np.ndarray, temperature: float) -> np.ndarray:
    z = (q - q.max()) / temperature
    e = np.exp(z)
    return e / e.sum()


class AgentPool:
    """All D3QN agents of one process (a vehicle host, the physical engine or the twin), one per vehicle id."""

    learns = True

    def __init__(self, cfg: AgentConfig, state_dim: int, n_actions: int, capacity: int = 64):
        capacity = max(1, capacity)
        self.cfg = cfg
        self.layout = Layout(state_dim, n_actions, cfg.hidden, cfg.head_hidden)
        self.temperature_decay = cfg.temperature_decay
        self._cap = 0
        self.slot_of: dict[str, int] = {}
        self.ids: list[str | None] = []
        self.rngs: list[np.random.Generator | None] = []
        self._scratch: dict[str, torch.Tensor] = {}  # reused gather buffers (no page faults per call)
        self._scratch_views: dict[tuple[str, int], dict[str, torch.Tensor]] = {}
        self._grow(capacity)

    # ---- storage ------------------------------------------------------------------------------
    def _grow(self, capacity: int) -> None:
        old = self._cap
        if capacity <= old:
            return
        P, S, R = self.layout.size, self.layout.state_dim, self.cfg.buffer_size

        def grow_t(t: torch.Tensor | None, shape, dtype=torch.float32):
            new = torch.zeros((capacity, *shape), dtype=dtype)
            if t is not None:
                new[:old] = t
            return new

        def grow_a(a: np.ndarray | None, shape, dtype):
            new = np.zeros((capacity, *shape), dtype=dtype)
            if a is not None:
                new[:old] = a
            return new

        g = getattr
        self.online = grow_t(g(self, "online", None), (P,))
        self.target = grow_t(g(self, "target", None), (P,))
        self.adam_m = grow_t(g(self, "adam_m", None), (P,))
        self.adam_v = grow_t(g(self, "adam_v", None), (P,))
        self.adam_step = grow_t(g(self, "adam_step", None), ())  # float32, as the fused Adam kernel wants
        self.buf_s = grow_a(g(self, "buf_s", None), (R, S), np.float32)
        self.buf_a = grow_a(g(self, "buf_a", None), (R,), np.int64)
        self.buf_r = grow_a(g(self, "buf_r", None), (R,), np.float32)
        self.buf_s2 = grow_a(g(self, "buf_s2", None), (R, S), np.float32)
        self.buf_size = grow_a(g(self, "buf_size", None), (), np.int64)
        self.buf_ptr = grow_a(g(self, "buf_ptr", None), (), np.int64)
        self.temperature = grow_a(g(self, "temperature", None), (), np.float64)
        self.updates = grow_a(g(self, "updates", None), (), np.int64)
        self.ids += [None] * (capacity - old)
        self.rngs += [None] * (capacity - old)
        self._cap = capacity
        self._row_views()

    def _row_views(self) -> tuple[list[torch.Tensor], ...]:
        """Per-slot row views of the state tensors, for the foreach/fused kernels (built once, not per call)."""
        state = (self.online, self.target, self.adam_m, self.adam_v, self.adam_step)
        if getattr(self, "_rows_of", None) is None or any(a is not b for a, b in zip(self._rows_of, state, strict=False)):
            self._rows_of = state
            self._rows = tuple(list(t.unbind(0)) for t in state)
        return self._rows

    def _gather(self, role: str, rows: list[torch.Tensor] | None, ids: list[int]) -> dict[str, torch.Tensor]:
        """Rows `ids` (of the row views `rows`) copied into the reusable buffer `role`; returns its named
        parameter views. torch.stack(out=) into a warm buffer is the fastest gather of a few large rows."""
        n = len(ids)
        buf = self._scratch.get(role)
        if buf is None or buf.shape[0] < n:
            buf = self._scratch[role] = torch.empty(max(n, 8), self.layout.size)
            self._scratch_views = {k: v for k, v in self._scratch_views.items() if k[0] != role}
        if rows is not None:
            torch.stack([rows[i] for i in ids], out=buf[:n])
        views = self._scratch_views.get((role, n))
        if views is None:
            views = self._scratch_views[(role, n)] = param_views(self.layout, buf[:n])
        return views

    def __len__(self) -> int:
        return len(self.slot_of)

    def __contains__(self, agent_id: str) -> bool:
        return agent_id in self.slot_of

    def slot(self, agent_id: str) -> int:
        return self.slot_of[agent_id]

    def add(self, agent_id: str, seed: int, state: AgentState | None = None, stream: Stream | None = None) -> int:
        """Create agent `agent_id`; cold (seeded init) or from `state`. Its random stream starts from `seed`,
        or continues from `stream` (an agent moved from another pool). Nothing changes if either is bad."""
        if agent_id in self.slot_of:
            raise KeyError(f"agent {agent_id} already exists")
        if state is not None:
            self.validate_state(state)
        rng = np.random.default_rng(seed) if stream is None else generator_of(stream)
        try:
            slot = self.ids.index(None)
        except ValueError:
            slot = self._cap
            self._grow(max(64, 2 * self._cap))
        self.ids[slot] = agent_id
        self.slot_of[agent_id] = slot
        self.rngs[slot] = rng
        if state is None:  # a state brings its own weights: skip the (QR-based) orthogonal init
            params = init_params(self.layout, self.cfg.init_gain, seed)
            self.online[slot] = params
            self.target[slot] = params
        self.adam_m[slot] = 0.0
        self.adam_v[slot] = 0.0
        self.adam_step[slot] = 0
        self.buf_size[slot] = 0
        self.buf_ptr[slot] = 0
        self.temperature[slot] = self.cfg.temperature_start
        self.updates[slot] = 0
        if state is not None:
            self._apply_state(slot, state, {"weights", "optimizer", "replay", "temperature"})
        return slot

    def remove(self, agent_id: str) -> AgentState:
        """Delete the agent and return its final state."""
        state = self.export_state(agent_id)
        slot = self.slot_of.pop(agent_id)
        self.ids[slot] = None
        self.rngs[slot] = None
        return state

    # ---- state export / import ------------------------------------------------------------------
    def export_stream(self, agent_id: str) -> Stream:
        return export_stream(self.rngs[self.slot_of[agent_id]])

    def export_state(self, agent_id: str, optimizer: bool = True, replay: bool = True) -> AgentState:
        i = self.slot_of[agent_id]
        state: AgentState = {
            "arch": self.layout.signature,
            "online": self.online[i].numpy().copy(),
            "target": self.target[i].numpy().copy(),
            "temperature": float(self.temperature[i]),
            "updates": int(self.updates[i]),
        }
        if optimizer:
            state["adam_m"] = self.adam_m[i].numpy().copy()
            state["adam_v"] = self.adam_v[i].numpy().copy()
            state["adam_step"] = int(self.adam_step[i].item())
        if replay:
            n, R = int(self.buf_size[i]), self.cfg.buffer_size
            # chronological order, oldest first
            order = (np.arange(n) + (int(self.buf_ptr[i]) if n == R else 0)) % R
            state["replay"] = {
                "s": self.buf_s[i, order].copy(),
                "a": self.buf_a[i, order].copy(),
                "r": self.buf_r[i, order].copy(),
                "s2": self.buf_s2[i, order].copy(),
            }
            # where the next transition goes: with a full buffer, sampling indices and overwrites depend on it
            state["replay_ptr"] = int(self.buf_ptr[i])
        return state

    def validate_state(self, state: AgentState) -> None:
        """Raise AgentStateError unless `state` can be applied whole to an agent of this pool."""
        check_d3qn_state(self.cfg, self.layout, state)

    def apply_sync(self, agent_id: str, carried: AgentState) -> None:
        """A twin sync (D3QN.sync_content): the weights always, the optimiser and replay when it carries them,
        never the temperature (each agent keeps its own)."""
        parts = ({"weights"} | ({"optimizer"} if "adam_m" in carried else set())
                 | ({"replay"} if "replay" in carried else set()))
        self.import_state(agent_id, carried, parts)

    def import_state(self, agent_id: str, state: AgentState, parts: set[str] | None = None) -> None:
        """Apply `state` to an existing agent, all or nothing. parts: any of weights, optimizer, replay,
        temperature (default: everything the state carries)."""
        self.validate_state(state)
        self._apply_state(self.slot_of[agent_id], state, parts or {"weights", "optimizer", "replay", "temperature"})

    def _apply_state(self, i: int, state: AgentState, parts: set[str]) -> None:
        # only called after validate_state: nothing below can fail half-way
        if "weights" in parts:
            self.online[i] = torch.from_numpy(state["online"])
            self.target[i] = torch.from_numpy(state["target"])
            self.updates[i] = state["updates"]
        if "optimizer" in parts and "adam_m" in state:
            self.adam_m[i] = torch.from_numpy(state["adam_m"])
            self.adam_v[i] = torch.from_numpy(state["adam_v"])
            self.adam_step[i] = state["adam_step"]
        if "replay" in parts and "replay" in state:
            rep, R = state["replay"], self.cfg.buffer_size
            n = len(rep["a"])
            # chronological in the state; a full buffer goes back to its old storage order (oldest at ptr)
            ptr = state.get("replay_ptr", n % R)
            at = (np.arange(n) + (ptr if n == R else 0)) % R
            self.buf_s[i, at], self.buf_a[i, at] = rep["s"], rep["a"]
            self.buf_r[i, at], self.buf_s2[i, at] = rep["r"], rep["s2"]
            self.buf_size[i] = n
            self.buf_ptr[i] = ptr
        if "temperature" in parts:
            self.temperature[i] = state["temperature"]

    # ---- acting ---------------------------------------------------------------------------------
    @torch.inference_mode()
    def q_values(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        ids = np.asarray(slots, dtype=np.int64).tolist()
        x = torch.from_numpy(np.asarray(states, dtype=np.float32)).unsqueeze(1)
        q, _ = _forward(self._gather("online", self._row_views()[0], ids), x)
        return q[:, 0, :].double().numpy()

    def act(self, slots: np.ndarray, obs: Observations) -> np.ndarray:
        """Boltzmann actions for agents `slots` on their observations `obs.states` [n, S]; one forward pass for
        all, each at its own temperature unless `obs.temperature` sets one."""
        if len(slots) == 0:
            return np.zeros(0, dtype=np.int64)
        q = self.q_values(slots, obs.states)
        temps = self.temperature[slots] if obs.temperature is None else obs.temperature
        actions = np.empty(len(slots), dtype=np.int64)
        for k, slot in enumerate(slots):
            p = boltzmann_probabilities(q[k], float(temps[k]))
            # inverse-CDF draw from the agent's own stream
            actions[k] = min(int(np.searchsorted(np.cumsum(p), self.rngs[slot].random())), len(p) - 1)
        return actions

    # ---- learning -------------------------------------------------------------------------------
    def store(self, slot: int, s: np.ndarray, a: int, r: float, s2: np.ndarray) -> None:
        p = int(self.buf_ptr[slot])
        self.buf_s[slot, p], self.buf_a[slot, p], self.buf_r[slot, p], self.buf_s2[slot, p] = s, a, r, s2
        self.buf_ptr[slot] = (p + 1) % self.cfg.buffer_size
        self.buf_size[slot] = min(int(self.buf_size[slot]) + 1, self.cfg.buffer_size)

    @torch.inference_mode()  # no autograd anywhere: the backward below is written out by hand
    def learn(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        """One gradient step for every agent in `slots` whose buffer is ready; returns, per agent that stepped, its
        TD loss, its mean Q(s, a) over the batch, and its temperature and replay size after the step (the
        training curves: twinloop.curves)."""
        cfg = self.cfg
        slots = np.asarray(slots, dtype=np.int64)
        ready = slots[self.buf_size[slots] >= cfg.learning_starts]
        if len(ready) == 0:
            return {}
        B = cfg.batch_size
        batch = np.stack([self.rngs[s].choice(int(self.buf_size[s]), B, replace=False) for s in ready])
        rows = ready[:, None]
        s = torch.from_numpy(self.buf_s[rows, batch])
        a = torch.from_numpy(self.buf_a[rows, batch])
        r = torch.from_numpy(self.buf_r[rows, batch])
        s2 = torch.from_numpy(self.buf_s2[rows, batch])
        r_online, r_target, r_m, r_v, r_step = self._row_views()
        ids = ready.tolist()

        # separate forwards for s and s' (not one over [s; s']): a different batch size may round differently
        online = self._gather("online", r_online, ids)
        a_star = _forward(online, s2)[0].argmax(dim=-1, keepdim=True)
        q_next = _forward(self._gather("target", r_target, ids), s2)[0].gather(-1, a_star).squeeze(-1)
        y = r + cfg.gamma * q_next
        q_all, saved = _forward(online, s)
        q = q_all.gather(-1, a.unsqueeze(-1)).squeeze(-1)
        loss = F.smooth_l1_loss(q, y, reduction="none").mean(dim=1)  # [n], one loss per agent

        # d(mean smooth-L1)/dq, scattered onto the taken actions
        dq_taken = (q - y).clamp(-1.0, 1.0) * (1.0 / B)
        dq = torch.zeros_like(q_all).scatter_(-1, a.unsqueeze(-1), dq_taken.unsqueeze(-1))
        grads = self._gather("grad", None, ids)
        _backward(online, grads, saved, dq)
        grad = self._scratch["grad"][: len(ready)]  # each agent's gradient is its own row

        grad.mul_((cfg.grad_clip_norm / (grad.norm(dim=1, keepdim=True) + 1e-6)).clamp(max=1.0))
        # Adam (torch.optim.Adam maths, coupled L2 weight decay) as one fused kernel, in place on each
        # agent's own rows: every agent keeps its own moments and step count
        params = [r_online[i] for i in ids]
        steps = [r_step[i] for i in ids]
        torch._foreach_add_(steps, 1.0)
        b1, b2 = cfg.adam_betas
        torch._fused_adam_(
            params, list(grad.unbind(0)), [r_m[i] for i in ids], [r_v[i] for i in ids], [], steps,
            amsgrad=False, lr=cfg.lr, beta1=b1, beta2=b2, weight_decay=cfg.weight_decay, eps=cfg.adam_eps,
            maximize=False,
        )  # fmt: skip
        torch._foreach_lerp_([r_target[i] for i in ids], params, cfg.target_tau)
        self.updates[ready] += 1
        temp = self.temperature[ready]
        self.temperature[ready] = np.where(temp > cfg.temperature_min, temp * self.temperature_decay, temp)
        return {"td_loss": loss.double().numpy(), "mean_q": q.mean(dim=1).double().numpy(),
                "temperature": self.temperature[ready].copy(), "replay_size": self.buf_size[ready].astype(np.float64)}
