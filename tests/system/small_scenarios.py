"""The small scenarios many tests run: a 6 m hemisphere, 0.5 m voxels, c* = 3, 2.5 m sensors.

One description (``small_dict``), so the tests that share it share one coverage-field layout (a
compile-cache hit) and a change to the small set-up is made once. ``small_hybrid`` builds the
scenario, ``small_toml`` writes a scenario file of the same tables with its own name, seed, time and
extra tables (TOML written by tomli-w).
"""
from __future__ import annotations

import copy

import tomli_w

from taichi_cov.scenario import scenario_from_dict

#: agent defaults of the small scenarios (``lean``: without the yaw-rate limit and gains, which then
#: take the scenario defaults)
_DEFAULTS = {"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0}
_GAINS = {"yaw_rate_max": 1.0, "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05}
#: two agents of the local protocol placed apart in the hemisphere
LOCAL_PAIR = [{"position": [1.5, 0.0, 1.0]}, {"position": [-1.5, 0.0, 1.0]}]


def small_dict(protocol: str = "hybrid", *, name: str = "small-hybrid", seed: int | None = 1,
               time: dict | None = None, agents: list | None = None, lean: bool = False, **over) -> dict:
    """The scenario as a dict: three agents, T* = 60 s, ε1 = 50 (hybrid); ``over`` replaces whole tables.

    ``lean`` leaves out what the scenario files of the tests never set (ε3, the schedule, the yaw-rate
    limit and the gains), so those keep their defaults."""
    d: dict = {"name": name, "protocol": protocol}
    if seed is not None:
        d["seed"] = seed
    d.update({"domain": {"kind": "hemisphere", "radius": 6.0}, "grid": {"spacing": 0.5},
              "time": time or {"dt": 0.2, "t_final": 240.0, "log_every": 1.0}, "coverage": {"c_star": 3.0}})
    if protocol == "hybrid":
        d["battery"] = {"t_star": 60.0, "lifespans": [55.0, 60.0]}
        d["automaton"] = {"eps1": 50.0, "eps2": 0.5, "kappa": 1.5, "scan_yaw_rate": 1.0}
        if not lean:
            d["battery"]["schedule"] = "theorem3"
            d["automaton"]["eps3"] = 0.3
    d["defaults"] = dict(_DEFAULTS) if lean else {**_DEFAULTS, **_GAINS}
    d["agents"] = [{} for _ in range(3)] if agents is None else agents
    d.update(over)
    return copy.deepcopy(d)  # the caller's to change: nothing shared with LOCAL_PAIR or another call


def small_hybrid(**over):
    """The small hybrid scenario (three agents, 240 s), with whole tables replaced by ``over``."""
    return scenario_from_dict(small_dict("hybrid", **over), source="small-hybrid")


def small_toml(name: str, protocol: str = "hybrid", *, seed: int | None = 1, time: dict | None = None,
               agents: list | None = None, extra: str = "", **over) -> str:
    """A scenario file of the small set-up (``small_dict(lean=True)``); ``extra`` is TOML text placed
    before ``[defaults]`` (a ``[controllers]`` or ``[settings.*]`` table, say)."""
    d = small_dict(protocol, name=name, seed=seed, time=time or {"dt": 0.2, "t_final": 30.0}, agents=agents,
                   lean=True, **over)
    defaults, team = d.pop("defaults"), d.pop("agents")
    extra = "\n" + extra.strip() + "\n\n" if extra.strip() else ""
    agents = "".join(f"\n[[agents]]\n{tomli_w.dumps(a)}" for a in team)  # tomli-w writes empty tables inline
    return tomli_w.dumps(d) + extra + tomli_w.dumps({"defaults": defaults}) + agents


def small_hybrid_toml(name: str, seed: int, time: dict) -> str:
    """The small hybrid scenario file with its own ``name``, ``seed`` and ``[time]`` table."""
    return small_toml(name, "hybrid", seed=seed, time=time)


def disturbances_toml(*, dropout_rate: float = 0.05, loss_rate: float = 0.004, kinds: tuple = ("battery", "gust",
                      "noise", "dropout", "loss")) -> str:
    """A ``[disturbances]`` TOML fragment to append to a scenario: the listed kinds with the tests' usual
    parameters, the dropout and loss rates given (tests that need events often raise them)."""
    tables = {"battery": {"spread": 3.0}, "gust": {"sigma": 0.2, "tau": 3.0, "cap": 0.3},
              "noise": {"sigma": 0.05, "cap": 0.1}, "dropout": {"rate": dropout_rate, "mean_duration": 2.0},
              "loss": {"rate": loss_rate}}
    return "\n" + tomli_w.dumps({"disturbances": {k: tables[k] for k in kinds}})


#: every kind of disturbance at once, as a TOML fragment to append to a scenario (the disturbed-run tests)
ALL_DISTURBANCES = disturbances_toml()


_LOCAL_PAIR_TOML = """
name = "{name}"
protocol = "local"
seed = 1
[domain]
kind = "hemisphere"
radius = 4.0
[grid]
spacing = {spacing}
[time]
dt = {dt}
t_final = {t_final}
[coverage]
c_star = 3.0
[defaults]
sensing_range = {sensing}
body_radius = 0.3
mu = 20.0
u_max = 1.0
[[agents]]
position = [1.0, 0.0, 1.0]
[[agents]]
position = [-1.0, 0.0, 1.0]
{extra}
"""


def local_pair_toml(name: str, *, spacing="0.5", dt="0.1", t_final="2.0", sensing="2.0", extra="") -> str:
    """Two agents of the local protocol in a 4 m hemisphere, as a scenario file's text; every field is written as
    given (a bad-input test passes the text it wants to see refused)."""
    return _LOCAL_PAIR_TOML.format(name=name, spacing=spacing, dt=dt, t_final=t_final, sensing=sensing, extra=extra)
