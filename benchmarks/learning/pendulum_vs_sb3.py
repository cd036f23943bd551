"""Pendulum-v1: daisyd's SAC against Stable-Baselines3 2.9.2's SAC, side by side, one thread each.

Both use SB3's default hyper-parameters (2x256 networks, batch 256, lr 3e-4, tau 0.005, gamma 0.99,
one update per step after 100 random steps, automatic entropy tuning); daisyd's KL penalty is off
(``--kl-weight`` sets it). Each seed runs daisyd then SB3, so the two see the same machine load.
The figure is the mean return of the deterministic policy over 10 evaluation episodes at the end;
steps per second count training only (evaluation excluded for both), per wall-clock second and per
CPU second of the process (the latter does not depend on what else the shared machine runs).

    .venv/bin/python benchmarks/learning/pendulum_vs_sb3.py --seeds 0 1 --steps 20000 \
        --out benchmarks/learning/results/pendulum_vs_sb3.json

or, on a busy machine, the two side by side as two processes (compare ``steps_per_cpu_s``)::

    .venv/bin/python benchmarks/learning/pendulum_vs_sb3.py --impls daisyd --out .../pendulum_daisyd.json &
    .venv/bin/python benchmarks/learning/pendulum_vs_sb3.py --impls sb3 --out .../pendulum_sb3.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from daisyd.learning.sac import SACConfig, evaluate_gym, train_gym


def run_sb3(steps: int, seed: int, eval_episodes: int) -> dict[str, float]:
    import gymnasium as gym
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), seed=seed, device="cpu", learning_starts=100, verbose=0)
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ret = evaluate_gym("Pendulum-v1", lambda o: model.predict(o, deterministic=True)[0], eval_episodes,
                       seed=10_000 + steps)
    return {"final_return": round(ret, 1), "train_s": round(wall, 1), "steps_per_s": round(steps / wall, 1),
            "cpu_s": round(cpu, 1), "steps_per_cpu_s": round(steps / cpu, 1)}


def run_ours(steps: int, seed: int, eval_episodes: int, kl_weight: float) -> dict[str, float]:
    r = train_gym("Pendulum-v1", steps, seed, SACConfig(kl_weight=kl_weight), learning_starts=100,
                  eval_every=steps, eval_episodes=eval_episodes)
    cpu = r.cpu_s
    return {"final_return": round(r.final_return, 1), "train_s": round(r.wall_s, 1),
            "steps_per_s": round(r.steps_per_s, 1), "cpu_s": round(cpu, 1), "steps_per_cpu_s": round(steps / cpu, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--kl-weight", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--impls", nargs="+", choices=["daisyd", "sb3"], default=["daisyd", "sb3"],
                    help="which implementations to run (two processes, one each, see the same load)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for seed in args.seeds:
        for impl in args.impls:
            r = (run_ours(args.steps, seed, args.eval_episodes, args.kl_weight) if impl == "daisyd"
                 else run_sb3(args.steps, seed, args.eval_episodes))
            row = {"impl": impl, "seed": seed, "steps": args.steps, "threads": args.threads, **r}
            print(json.dumps(row), flush=True)
            rows.append(row)
    summary = {}
    for impl in args.impls:
        mine = [r for r in rows if r["impl"] == impl]
        summary[impl] = {"mean_final_return": round(float(np.mean([r["final_return"] for r in mine])), 1),
                         "mean_steps_per_s": round(float(np.mean([r["steps_per_s"] for r in mine])), 1),
                         "mean_steps_per_cpu_s": round(float(np.mean([r["steps_per_cpu_s"] for r in mine])), 1)}
    print(json.dumps({"summary": summary}))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"rows": rows, "summary": summary}, indent=1) + "\n")


if __name__ == "__main__":
    main()
