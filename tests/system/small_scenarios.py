"""The small hybrid scenarios several system tests run (a 6 m hemisphere, 0.5 m voxels, three agents).

One text, so the tests that share it also share one coverage-field layout (Taichi 1.7 allows a few
dozen sparse fields per process; README deviation 19).
"""
from taichi_cov.scenario import scenario_from_dict


def small_hybrid(**over):
    d = {
        "name": "small-hybrid", "protocol": "hybrid", "seed": 1,
        "domain": {"kind": "hemisphere", "radius": 6.0},
        "grid": {"spacing": 0.5},
        "time": {"dt": 0.2, "t_final": 240.0, "log_every": 1.0},
        "coverage": {"c_star": 3.0},
        "battery": {"t_star": 60.0, "lifespans": [55.0, 60.0], "schedule": "theorem3"},
        "automaton": {"eps1": 50.0, "eps2": 0.5, "eps3": 0.3, "kappa": 1.5, "scan_yaw_rate": 1.0},
        "defaults": {"sensing_range": 2.5, "body_radius": 0.3, "mu": 20.0, "u_max": 1.0, "yaw_rate_max": 1.0,
                     "k_u": 0.05, "k_v": 0.05, "k_w": 0.05, "k_s": 0.05},
        "agents": [{}, {}, {}],
    }
    for k, v in over.items():
        d[k] = v
    return scenario_from_dict(d, source="small-hybrid")



def small_hybrid_toml(name: str, seed: int, time: str) -> str:
    """The scenario file, with its own ``name``, ``seed`` and ``[time]`` table body."""
    return f"""
name = "{name}"
protocol = "hybrid"
seed = {seed}
[domain]
kind = "hemisphere"
radius = 6.0
[grid]
spacing = 0.5
[time]
{time.strip()}
[coverage]
c_star = 3.0
[battery]
t_star = 60.0
lifespans = [55.0, 60.0]
[automaton]
eps1 = 50.0
eps2 = 0.5
kappa = 1.5
scan_yaw_rate = 1.0
[defaults]
sensing_range = 2.5
body_radius = 0.3
mu = 20.0
u_max = 1.0
[[agents]]
[[agents]]
[[agents]]
"""
