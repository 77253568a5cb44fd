"""The methods of Table I and the baselines: their names and what each means (torch-free: the orchestrator reads
them too).

Names: random, online, offline, offline-warmup, offline-learning, offline-reference, exploit-<T>, dt-k<k>[-<T>],
dt-multi-k<k>[-<T>], dt-detect[-<T>], dt-oracle[-<T>] (T = T_DT in simulated seconds, default the scenario's), and
the baselines greedy-oracle, least-loaded, nearest-rsu, local-only (twinloop.baselines). dt-oracle triggers the
twin at the run's true change times (`twinloop.detector.oracle_trigger_times`), as a change detector without delay
or false alarms would. The Offline variants (twinloop.offline) deploy the agents of another seed's Online run:
`offline` its final agents frozen at tau_min, `offline-warmup` its agents at the warm-up's end frozen at tau_min
(trained before any shift), `offline-learning` its final agents learning on at their own temperature (a warm
start), `offline-reference` as the reference code behaved, and `offline-from-<scenario>` the final agents of Online
runs on another shipped scenario, frozen at tau_min: weights trained in another world. `all` is the ten rows of Table I, `baselines` the
four rows that bound them. Every learning row learns with the policy `--policy` names (default d3qn); a baseline
is a policy of its own.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from twinloop.policies import DEFAULT_POLICY, check_policy_name, load_policy
from twinloop.scenario import ScenarioError

TABLE_I = ["random", "online", "offline", "exploit-250", "exploit-500", "dt-k1", "dt-k2", "dt-k4",
           "dt-multi-k1", "dt-multi-k2"]  # fmt: skip
OFFLINE = {"offline": "paired", "offline-warmup": "warmup", "offline-learning": "learning",
           "offline-reference": "reference"}  # name -> MethodSpec.offline
OFFLINE_ROWS = {"paired": "Offline", "warmup": "Offline (warm-up)", "learning": "Offline + learning",
                "reference": "Offline (reference)"}
TRANSFER_PREFIX = "offline-from-"  # offline-from-<scenario>: Offline with agents trained on another scenario
SOURCE_PREFIX = "online@"  # the name of such a variant's source Online runs (never asked for by name)
BASELINES = {"greedy-oracle": "Greedy oracle", "least-loaded": "Least loaded", "nearest-rsu": "Nearest RSU",
             "local-only": "Local only"}  # name (= its registered policy) -> row label


@dataclass(frozen=True)
class MethodSpec:
    name: str
    policy: str = DEFAULT_POLICY
    learning: bool = True
    k: int | None = None  # twin triggers per phase; None = no twin
    t_dt_s: float | None = None  # None: the scenario's T_DT
    multi: bool = False
    exploit: bool = False
    offline: str = ""  # an OFFLINE variant ("paired", "warmup", "learning", "reference"): twinloop.offline
    detect: bool = False  # the twin triggers when the change detector fires (twinloop.detector), not on a schedule
    oracle: bool = False  # the twin triggers at the run's true change times (twinloop.detector), known in advance
    trained_on: str = ""  # Offline: the scenario its source Online runs ran on ("": the run's own)

    @property
    def is_online(self) -> bool:
        """An Online run: the row, or the source run of an `offline-from-<scenario>` (which leaves its agents)."""
        return self.name == "online" or self.name.startswith(SOURCE_PREFIX)

    def source(self) -> MethodSpec:
        """The Online run whose agents this Offline variant deploys (named for its scenario where it is another)."""
        name = f"{SOURCE_PREFIX}{self.trained_on}" if self.trained_on else "online"
        return MethodSpec(name, policy=self.policy, trained_on=self.trained_on)

    @property
    def label(self) -> str:
        """The row name used in Table I; a learning row of another policy than d3qn names it."""
        if self.policy == "random":
            return "Random"
        if self.name in BASELINES:
            return BASELINES[self.name]
        return self._row if self.policy == DEFAULT_POLICY else f"{self._row} [{self.policy}]"

    @property
    def _row(self) -> str:
        t = f"T_DT={self.t_dt_s:g}" if self.t_dt_s is not None else "T_DT=500"
        if self.trained_on and self.offline:
            return f"Offline (from {self.trained_on})"
        if self.trained_on:
            return f"Online ({self.trained_on})"
        if self.offline:
            return OFFLINE_ROWS[self.offline]
        if self.exploit:
            return f"Exploit ({t})"
        if self.detect:
            return f"DT detect ({t})"
        if self.oracle:
            return f"DT oracle ({t})"
        if self.k is None:
            return "Online"
        return f"DT {'multi ' if self.multi else ''}k={self.k} ({t})"


def parse_method(name: str, policy: str = DEFAULT_POLICY) -> MethodSpec:
    """What method `name` means, its learning rows learning with `policy` (a registered policy that learns)."""
    name = name.strip().lower()
    if name == "random" or name in BASELINES:
        return MethodSpec(name, policy=name, learning=False)
    spec = _learning_row(name)
    check_policy_name(policy)
    if not load_policy(policy).learns:
        raise ScenarioError(f"--policy {policy!r} does not learn: name it as a method instead (learning rows need "
                            "a policy that learns)")
    return MethodSpec(**{**spec.__dict__, "policy": policy})


def _learning_row(name: str) -> MethodSpec:
    if name == "online":
        return MethodSpec(name)
    if name in OFFLINE:  # only the warm start learns on
        return MethodSpec(name, learning=OFFLINE[name] == "learning", offline=OFFLINE[name])
    if m := re.fullmatch(rf"{TRANSFER_PREFIX}([a-z0-9][a-z0-9_-]*)", name):
        return MethodSpec(name, learning=False, offline="paired", trained_on=m[1])
    if m := re.fullmatch(r"exploit-(\d+(?:\.\d+)?)", name):
        return MethodSpec(name, k=1, t_dt_s=float(m[1]), exploit=True)
    if m := re.fullmatch(r"dt-(detect|oracle)(?:-(\d+(?:\.\d+)?))?", name):
        t_dt_s = float(m[2]) if m[2] else None
        return MethodSpec(name, t_dt_s=t_dt_s, detect=m[1] == "detect", oracle=m[1] == "oracle")
    if m := re.fullmatch(r"dt-(multi-)?k(\d+)(?:-(\d+(?:\.\d+)?))?", name):
        return MethodSpec(name, k=int(m[2]), t_dt_s=float(m[3]) if m[3] else None, multi=bool(m[1]))
    raise ScenarioError(
        f"unknown method {name!r}: use random, online, offline, offline-warmup, offline-learning, offline-reference, "
        f"{TRANSFER_PREFIX}<scenario>, "
        f"exploit-<T>, dt-k<k>[-<T>], dt-multi-k<k>[-<T>], dt-detect[-<T>], dt-oracle[-<T>], {', '.join(BASELINES)}, "
        "all or baselines"
    )


GROUPS = {"all": TABLE_I, "baselines": list(BASELINES)}


def parse_methods(text: str, policy: str = DEFAULT_POLICY) -> list[MethodSpec]:
    names = [m for n in text.split(",") if n.strip() for m in GROUPS.get(n.strip().lower(), [n])]
    specs = [parse_method(n, policy) for n in names]
    if len({s.name for s in specs}) != len(specs):
        raise ScenarioError("a method is listed twice")
    return specs
