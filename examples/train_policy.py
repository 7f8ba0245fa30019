"""Train the shipped ``policy`` local law: behaviour cloning of the gradient law, then PPO fine-tuning.

    pip install -e '.[rl]'     # from the checkout's root; CPU-only: torch's CPU build first (docs/learned.md)
    python examples/train_policy.py --out controllers/policy_default.npz --figure docs/figures/learned_curve.png

1. **Behaviour cloning** (torch): the gradient law (eq. 39a–d) is the teacher. Rollouts of
   ``rl.parallel_env("demo")`` are flown with the teacher's action plus Gaussian exploration noise
   (σ = ``--bc-noise``, so the data covers states the clean teacher never visits) and every acting
   agent's ``integrals`` observation is labelled with the teacher's clean action. A 8-64-64-4 tanh MLP
   (linear output, clipped to [−1, 1]) is fitted by mean-squared error with Adam.
2. **PPO fine-tuning** (Stable-Baselines3 over SuperSuit's parameter-sharing vector wrapper): the
   actor starts from the cloned weights (log σ = −2), the critic from scratch; reward −ΔE per agent.
3. The actor's deterministic mean is exported with :func:`taichi_cov.model.learned.save_policy` (plain arrays,
   no pickle) and a learning-curve figure is written.

The budget is set by ``--bc-episodes``, ``--bc-epochs`` and ``--ppo-steps`` (defaults: about 10 min on
a 2-core VM). Deterministic given ``--seed`` (torch's CPU kernels with one thread).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def teacher_actions(env) -> np.ndarray:
    """(N, 4) the gradient law's commands (eq. 39a–d) on the environment's current integrals, in [−1, 1]."""
    core = env.core
    sim = core.sim
    a = sim.local_integrals(sim.integrals)
    gains = np.array([[s.k_u, s.k_v, s.k_w, s.k_s] for s in sim.scenario.agents])
    return np.clip(gains * a[:, [1, 2, 3, 5]] / core.limits, -1.0, 1.0)


def collect(scenario: str, episodes: int, noise: float, seed: int, t_final: float) -> tuple[np.ndarray, np.ndarray]:
    """Behaviour-cloning data: (features, teacher action) of the acting agents."""
    from taichi_cov import rl

    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for ep in range(episodes):
        env = rl.parallel_env(scenario, seed=seed + ep, t_final=t_final)
        obs, infos = env.reset(seed=seed + ep)
        sigma = noise * (ep % 2)  # every other episode clean: the teacher's own state distribution too
        while env.agents:
            teach = teacher_actions(env)
            for i, ag in enumerate(env.possible_agents):
                if infos[ag]["acting"]:
                    xs.append(obs[ag]["integrals"])
                    ys.append(teach[i])
            act = np.clip(teach + sigma * rng.standard_normal(teach.shape), -1, 1)
            obs, _, _, _, infos = env.step({ag: act[i] for i, ag in enumerate(env.possible_agents)})
        env.close()
    return np.asarray(xs, dtype=np.float32), np.asarray(ys, dtype=np.float32)


def behaviour_clone(x: np.ndarray, y: np.ndarray, epochs: int, seed: int, hidden: int = 64):
    """Fit the MLP by MSE; returns (torch module of SB3's layout, loss per epoch)."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                        nn.Linear(hidden, 4))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs)
    X, Y = torch.from_numpy(x), torch.from_numpy(y)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(len(X), generator=gen)
        total = 0.0
        for k in range(0, len(X), 1024):
            idx = perm[k:k + 1024]
            pred = torch.clamp(net(X[idx]), -1, 1)
            loss = ((pred - Y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        sched.step()
        losses.append(total / len(X))
    return net, losses


class IntegralsOnly:
    """A ParallelEnv wrapper that observes only the ``integrals`` Box (what the ``policy`` plug-in sees)."""

    def __new__(cls, env):
        from pettingzoo.utils import BaseParallelWrapper

        class _W(BaseParallelWrapper):
            def observation_space(self, agent):
                return env.observation_space(agent)["integrals"]

            def reset(self, seed=None, options=None):
                obs, infos = self.env.reset(seed=seed, options=options)
                return {a: o["integrals"] for a, o in obs.items()}, _plain(infos)

            def step(self, actions):
                obs, rew, term, trunc, infos = self.env.step(actions)
                return {a: o["integrals"] for a, o in obs.items()}, rew, term, trunc, _plain(infos)

        return _W(env)


def _plain(infos: dict) -> dict:
    return {a: {"acting": float(i["acting"])} for a, i in infos.items()}


def ppo_finetune(bc_net, scenario: str, steps: int, seed: int, t_final: float, lr: float):
    """SB3 PPO from the cloned actor; returns (actor layers as numpy, curve: [(agent-steps, team episode return)])."""
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecMonitor

    from taichi_cov import rl

    env = IntegralsOnly(rl.parallel_env(scenario, seed=seed, t_final=t_final))
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = VecMonitor(ss.concat_vec_envs_v1(venv, 1, num_cpus=0, base_class="stable_baselines3"))
    n_agents = len(env.possible_agents)
    set_random_seed(seed)  # SuperSuit's ConcatVecEnv has no seed(): the env is seeded by its constructor
    model = PPO("MlpPolicy", venv, learning_rate=lr, n_steps=512, batch_size=512, n_epochs=5, gamma=0.99,
                gae_lambda=0.95, clip_range=0.1, ent_coef=0.0, verbose=0, device="cpu",
                policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh,
                                   log_std_init=-2.0))
    with torch.no_grad():  # the cloned actor: SB3's mlp_extractor.policy_net (Linear, Tanh, Linear, Tanh) + action_net
        pn, an = model.policy.mlp_extractor.policy_net, model.policy.action_net
        pn[0].weight.copy_(bc_net[0].weight), pn[0].bias.copy_(bc_net[0].bias)
        pn[2].weight.copy_(bc_net[2].weight), pn[2].bias.copy_(bc_net[2].bias)
        an.weight.copy_(bc_net[4].weight), an.bias.copy_(bc_net[4].bias)
    curve = []

    class Curve(BaseCallback):
        """The team's return of each finished episode (the sum of its agents' returns = the error reduction
        reached in the episode, percentage points), at the agent-steps done when it ended."""

        def _on_step(self) -> bool:
            ended = [info["episode"]["r"] for info in self.locals["infos"] if "episode" in info]
            if ended:
                curve.append((int(self.num_timesteps), float(np.sum(ended)) * n_agents / len(ended)))
            return True

    model.learn(total_timesteps=steps, callback=Curve())
    venv.close()
    pn, an = model.policy.mlp_extractor.policy_net, model.policy.action_net
    layers = [(pn[0].weight, pn[0].bias), (pn[2].weight, pn[2].bias), (an.weight, an.bias)]
    return [(w.detach().numpy().T.astype(np.float64), b.detach().numpy().astype(np.float64)) for w, b in layers], curve


def torch_layers(net) -> list:
    return [(net[k].weight.detach().numpy().T.astype(np.float64), net[k].bias.detach().numpy().astype(np.float64))
            for k in (0, 2, 4)]


def evaluate(policies: dict, scenario: str, t_final: float) -> dict:
    """Error reduction etc. of ``local = "gradient"`` and of ``local = "policy"`` with each file of ``policies``."""
    from taichi_cov import load_scenario
    from taichi_cov.step.simulation import Simulation

    base = load_scenario(scenario).with_overrides(t_final=t_final, snapshot_every=0.0)
    out = {}
    for label, path in {"gradient": None, **policies}.items():
        settings = dict(base.plugin_settings)
        if path is not None:
            settings["policy"] = {"path": str(path)}
        sc = base.with_overrides(local_controller="gradient" if path is None else "policy", plugin_settings=settings)
        with Simulation(sc) as sim:
            sim.step(int(round(t_final / sc.dt)))
            out[label] = {"error_reduction": sim.error_reduction, "covered_fraction": sim.covered_fraction,
                          "collisions": sim.collisions, "safety_interventions": sim.safety_interventions}
    return out


def figure(bc_losses: list, curve: list, levels: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    a0.semilogy(np.arange(1, len(bc_losses) + 1), bc_losses)
    a0.set_xlabel("epoch")
    a0.set_ylabel("MSE to the gradient law's action")
    a0.set_title("1. behaviour cloning")
    a0.grid(alpha=0.3)
    if curve:
        t, r = np.array(curve).T
        a1.plot(t, r, marker="o", label="PPO episodes (stochastic actor)")
    for (label, val), style in zip(levels.items(), ("--", ":")):
        a1.axhline(val, ls=style, color="k" if style == "--" else "C1", label=label)
    a1.legend(fontsize=8)
    a1.set_xlabel("PPO agent-steps")
    a1.set_ylabel("team return = error reduction in the episode [pp]")
    a1.set_title("2. PPO fine-tuning")
    a1.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="demo")
    p.add_argument("--out", default="policy.npz")
    p.add_argument("--figure", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bc-episodes", type=int, default=6)
    p.add_argument("--bc-t-final", type=float, default=1200.0)
    p.add_argument("--bc-noise", type=float, default=0.3)
    p.add_argument("--bc-epochs", type=int, default=60)
    p.add_argument("--ppo-steps", type=int, default=120000, help="PPO agent-steps (0: behaviour cloning only)")
    p.add_argument("--ppo-t-final", type=float, default=1200.0, help="PPO episode length [s]")
    p.add_argument("--ppo-lr", type=float, default=3e-5, help="PPO learning rate (Adam)")
    p.add_argument("--eval", default="demo:1200,experiment:600,hemisphere-10:1200",
                   help="scenario:seconds pairs to compare gradient and the result on")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from taichi_cov.model.learned import save_policy

    out = Path(args.out)
    if out.exists() and out.resolve() != Path("controllers/policy_default.npz").resolve():
        raise SystemExit(f"{out} exists: choose another --out (nothing is overwritten)")
    t0 = time.perf_counter()
    x, y = collect(args.scenario, args.bc_episodes, args.bc_noise, args.seed, args.bc_t_final)
    t_collect = time.perf_counter() - t0
    net, losses = behaviour_clone(x, y, args.bc_epochs, args.seed)
    t_bc = time.perf_counter() - t0
    print(f"behaviour cloning: {len(x)} samples in {t_collect:.0f} s, final MSE {losses[-1]:.4g} ({t_bc:.0f} s)")
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="train_policy_"))
    bc_path = save_policy(tmp / "bc.npz", [w for w, _ in torch_layers(net)], [b for _, b in torch_layers(net)])
    ref = evaluate({"bc": bc_path}, args.scenario, args.ppo_t_final)
    levels = {f"gradient law ({args.ppo_t_final:g} s, deterministic)": 100 * ref["gradient"]["error_reduction"],
              "behaviour cloning alone (deterministic)": 100 * ref["bc"]["error_reduction"]}
    layers, curve = torch_layers(net), []
    if args.ppo_steps:
        layers, curve = ppo_finetune(net, args.scenario, args.ppo_steps, args.seed, args.ppo_t_final,
                                     args.ppo_lr)
        print(f"PPO: {args.ppo_steps} agent-steps ({time.perf_counter() - t0:.0f} s so far)")
    meta = {"trainer": np.array("bc+ppo" if args.ppo_steps else "bc"), "bc_loss": np.asarray(losses),
            "ppo_curve": np.asarray(curve, dtype=np.float64).reshape(-1, 2), "seed": np.array(args.seed)}
    save_policy(out, [w for w, _ in layers], [b for _, b in layers], **meta)
    if args.figure:
        figure(losses, curve, levels, Path(args.figure))
    results = {}
    for item in filter(None, args.eval.split(",")):
        name, secs = item.split(":")
        results[name] = r = evaluate({"bc": bc_path, "policy": out}, name, float(secs))
        print(f"{name} ({secs} s): error reduction " + ", ".join(f"{k} {100 * v['error_reduction']:.1f} %"
                                                                  for k, v in r.items()))
    summary = {"samples": len(x), "bc_final_mse": losses[-1], "ppo_steps": args.ppo_steps, "ppo_curve": curve,
               "ppo_reference": ref, "args": vars(args),
               "train_seconds": time.perf_counter() - t0, "eval": results}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
