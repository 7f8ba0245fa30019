"""What a plug-in call costs per row (issue 32 item 4, deviation 123): µs per row of one ``command_batch`` call for
the rows of B teams (``pure_batch``: one call), of a call per team, and of the per-agent adapter (``command`` per
row), for the learned local law (``policy``) and the Lyapunov-barrier tracker (``lyapunov_barrier``, NumPy and,
with Taichi on the CPU, its compiled batch), N agents a team. Each figure is the fastest of ``--rounds``
interleaved rounds, with the range. Plain script::

    PYTHONPATH=. python benchmarks/plugins.py [--teams 1,8,64] [--agents 10] [--rounds 5]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from taichi_cov.control import LocalViews, TrackerViews
from taichi_cov.control.checker import tracker_views, twin_team
from taichi_cov.control.registry import load
from taichi_cov.scenario import AgentSpec
from taichi_cov.step.plugin_calls import PluginCaller, TeamRows, commands_for_teams

SPEC = AgentSpec(position=(0.0, 0.0, 1.0), yaw=0.0, body_radius=0.2, sensing_range=2.0, half_angle=1.0, mu=5.0,
                 u_max=1.0, yaw_rate_max=1.0)


def team_views(role: str, n: int, b: int):
    rng = np.random.default_rng(b)
    if role == "local":
        pos = rng.normal(size=(n, 3)) * 3
        return LocalViews(agent=np.arange(n), time=1.0, position=pos, yaw=rng.uniform(-3, 3, n),
                          a=rng.normal(0, 2, (n, 6)), e_hat=-np.abs(rng.normal(0, 5, n)),
                          e_hat_aug=-np.abs(rng.normal(0, 5, n)), positions=pos, voltages=np.full(n, 12.0),
                          specs=(SPEC,) * n)
    level = [v for v in tracker_views(SPEC, 3 * n, b) if v.roll == 0.0 and v.pitch == 0.0]
    while len(level) < n:
        level += twin_team(level)
    return TrackerViews.of(level[:n])


class _Adapted:
    """A plug-in offering only ``command``: the per-agent adapter's path."""

    role = "local"

    def __init__(self, inner) -> None:
        self.inner = inner

    def command(self, view):
        return self.inner.command(view)


def timed(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teams", default="1,8,64")
    ap.add_argument("--agents", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    n = args.agents
    cases = [("local", "policy", {}), ("tracker", "lyapunov_barrier", {"compiled": False})]
    try:
        import taichi as ti

        from taichi_cov.step.arch import init_taichi

        init_taichi("cpu")
        cases.append(("tracker", "lyapunov_barrier", {"compiled": None}))
    except Exception:  # noqa: BLE001 - no Taichi: the NumPy figures only
        ti = None
    print(f"µs per row, {n} agents a team; fastest of {args.rounds} rounds [range]")
    print(f"{'plug-in':>28} {'B':>4} {'one call':>20} {'a call per team':>20} {'per agent (adapter)':>20}")
    for role, name, kw in cases:
        cls = load(name)
        label = name + ("" if not kw else " (numpy)" if kw.get("compiled") is False else " (compiled)")
        for b in (int(x) for x in args.teams.split(",")):
            views = [team_views(role, n, k) for k in range(b)]

            def rows(pure: bool, adapter: bool):
                def make():
                    p = cls(SPEC, **kw) if kw else cls(SPEC)
                    return _Adapted(p) if adapter else p
                teams = []
                for v in views:
                    plugins = [make() for _ in range(n)]
                    teams.append(TeamRows(PluginCaller(None), np.arange(n), v, ["law"] * n, plugins, 1.0, 1))
                return teams

            joint, per_team, adapter = rows(True, False), rows(True, False), rows(False, True)
            repeat = max(1, 2000 // (b * n))
            got = {"one": [], "team": [], "agent": []}
            for _ in range(args.rounds):
                got["one"].append(timed(lambda: commands_for_teams(role, joint), repeat))
                cls.pure_batch, saved = False, getattr(cls, "pure_batch", False)
                try:
                    got["team"].append(timed(lambda: commands_for_teams(role, per_team), repeat))
                finally:
                    cls.pure_batch = saved
                got["agent"].append(timed(lambda: commands_for_teams(role, adapter), max(1, repeat // 4)))
            cell = {k: f"{1e6 * min(v) / (b * n):7.2f} [{1e6 * min(v) / (b * n):.2f}–{1e6 * max(v) / (b * n):.2f}]"
                    for k, v in got.items()}
            print(f"{label:>28} {b:>4} {cell['one']:>20} {cell['team']:>20} {cell['agent']:>20}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
