"""The small hybrid scenario several system tests run (a 6 m hemisphere, 0.5 m voxels, three agents).

One text, so the tests that share it also share one coverage-field layout (Taichi 1.7 allows a few
dozen sparse fields per process; README deviation 19).
"""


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
