"""Table I methods: names, labels and parsing."""

from __future__ import annotations

import pytest
import torch

from twinloop.methods import TABLE_I, MethodSpec, parse_method, parse_methods
from twinloop.scenario import ScenarioError

torch.set_num_threads(1)  # tiny matmuls; the machine is shared


# ---- method names and labels ---------------------------------------------------------------------------------


def test_table_i_names() -> None:
    assert TABLE_I == ["random", "online", "offline", "exploit-250", "exploit-500", "dt-k1", "dt-k2", "dt-k4",
                       "dt-multi-k1", "dt-multi-k2"]
    specs = parse_methods("all")
    assert [s.name for s in specs] == TABLE_I
    assert [s.label for s in specs] == [
        "Random", "Online", "Offline", "Exploit (T_DT=250)", "Exploit (T_DT=500)", "DT k=1 (T_DT=500)",
        "DT k=2 (T_DT=500)", "DT k=4 (T_DT=500)", "DT multi k=1 (T_DT=500)", "DT multi k=2 (T_DT=500)",
    ]
    assert len({s.label for s in specs}) == 10
    assert [s.name for s in parse_methods("all, offline-reference")] == [*TABLE_I, "offline-reference"]
    with pytest.raises(ScenarioError, match="twice"):
        parse_methods("online,all")


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("random", MethodSpec("random", policy="random", learning=False)),
        ("online", MethodSpec("online")),
        ("offline", MethodSpec("offline", learning=False, offline="paired")),
        ("offline-reference", MethodSpec("offline-reference", learning=False, offline="reference")),
        ("offline-warmup", MethodSpec("offline-warmup", learning=False, offline="warmup")),
        ("offline-learning", MethodSpec("offline-learning", offline="learning")),  # the warm start learns on
        ("offline-from-paper", MethodSpec("offline-from-paper", learning=False, offline="paired", trained_on="paper")),
        ("dt-detect-100", MethodSpec("dt-detect-100", t_dt_s=100.0, detect=True)),
        ("dt-oracle", MethodSpec("dt-oracle", oracle=True)),
        ("dt-oracle-250", MethodSpec("dt-oracle-250", t_dt_s=250.0, oracle=True)),
        ("exploit-250", MethodSpec("exploit-250", k=1, t_dt_s=250.0, exploit=True)),
        ("exploit-500", MethodSpec("exploit-500", k=1, t_dt_s=500.0, exploit=True)),
        ("dt-k1", MethodSpec("dt-k1", k=1)),
        ("dt-k2", MethodSpec("dt-k2", k=2)),
        ("dt-k4", MethodSpec("dt-k4", k=4)),
        ("dt-multi-k1", MethodSpec("dt-multi-k1", k=1, multi=True)),
        ("dt-multi-k2", MethodSpec("dt-multi-k2", k=2, multi=True)),
        ("dt-k2-250", MethodSpec("dt-k2-250", k=2, t_dt_s=250.0)),
        ("dt-multi-k4-100.5", MethodSpec("dt-multi-k4-100.5", k=4, t_dt_s=100.5, multi=True)),
        ("  Online ", MethodSpec("online")),
    ],
)
def test_parse_method(name: str, expected: MethodSpec) -> None:
    assert parse_method(name) == expected


@pytest.mark.parametrize(
    ("name", "label"),
    [("dt-k1", "DT k=1 (T_DT=500)"), ("exploit-250", "Exploit (T_DT=250)"), ("random", "Random"),
     ("online", "Online"), ("offline", "Offline"), ("offline-reference", "Offline (reference)"), ("dt-multi-k2", "DT multi k=2 (T_DT=500)"),
     ("dt-k2-250", "DT k=2 (T_DT=250)"), ("dt-multi-k4-100.5", "DT multi k=4 (T_DT=100.5)"),
     ("dt-detect", "DT detect (T_DT=500)"), ("dt-detect-250", "DT detect (T_DT=250)"),
     ("dt-oracle", "DT oracle (T_DT=500)"), ("dt-oracle-250", "DT oracle (T_DT=250)"),
     ("offline-warmup", "Offline (warm-up)"), ("offline-learning", "Offline + learning"),
     ("offline-from-spider", "Offline (from spider)")],
)
def test_labels(name: str, label: str) -> None:
    assert parse_method(name).label == label


@pytest.mark.parametrize("bad", ["", "bogus", "dt", "dt-k", "dt-kx", "exploit", "exploit-", "dt-k1-", "online2",
                                 "random-1", "dt-single-k1", "dt-oracle-", "dt-oracle-k1", "offline-warm",
                                 "offline-paired", "offline-from-", "offline-from-a/b"])
def test_unknown_method_raises(bad: str) -> None:
    with pytest.raises(ScenarioError, match="unknown method.*offline-warmup, offline-learning"):
        parse_method(bad)


def test_parse_methods_list() -> None:
    assert [s.name for s in parse_methods("online, dt-k1,random,")] == ["online", "dt-k1", "random"]
    assert [s.name for s in parse_methods(" ALL ")] == TABLE_I
    with pytest.raises(ScenarioError, match="twice"):
        parse_methods("online,dt-k1,online")
    with pytest.raises(ScenarioError, match="unknown method"):
        parse_methods("online,nope")


# ---- run_method on the grid-walk stand-in -------------------------------------------------------------------
