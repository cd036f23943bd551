"""CPU time of one SAC update as the primitives' runs make it: forward's configuration (critics of
128 units on the phase and the body's features, batch 256, the actor every second step, KL penalty),
the policy held to the mirror symmetry, a replay buffer of 20,000 transitions, one thread.

    .venv/bin/python benchmarks/learning/sac_step.py [--updates 2000] [--repeats 3] [--layer-norm] [--json]

Prints the median over ``--repeats`` of the CPU ms per update for each controller. Run it at two
commits on a quiet core to compare them: a pipeline seed makes about 72,000 of these updates.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from daisyd.learning.critic import CRITIC_DIM
from daisyd.learning.policies import ACT_DIM, CONTROLLERS, OBS_DIM, make_actor
from daisyd.learning.sac import SAC, ReplayBuffer
from daisyd.learning.train import default_sac_config


def ms_per_update(controller: str, updates: int, layer_norm: bool, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    config = default_sac_config("forward")
    if layer_norm:
        config = replace(config, critic_layer_norm=True)
    agent = SAC(OBS_DIM, ACT_DIM, make_actor(controller, rng, -1.0, "mirror", 0.2), config,
                critic_obs_dim=CRITIC_DIM)
    n = 20_000
    buf = ReplayBuffer(OBS_DIM, ACT_DIM, n, seed=seed, critic_obs_dim=CRITIC_DIM)

    def arr(*shape: int) -> np.ndarray:
        return rng.normal(size=shape).astype(np.float32)

    buf.add_many(arr(n, OBS_DIM), arr(n, ACT_DIM), arr(n), arr(n, OBS_DIM), np.zeros(n, np.float32),
                 critic_obs=arr(n, CRITIC_DIM), next_critic_obs=arr(n, CRITIC_DIM))
    agent.snapshot_old_policy()
    for _ in range(50):
        agent.update(buf.sample(config.batch_size))
    start = time.process_time()
    for _ in range(updates):
        agent.update(buf.sample(config.batch_size))
    return (time.process_time() - start) / updates * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--layer-norm", action="store_true", help="layer-normalised critics (SACConfig.critic_layer_norm)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {c: round(statistics.median(ms_per_update(c, args.updates, args.layer_norm) for _ in range(args.repeats)), 3)
           for c in CONTROLLERS}
    if args.json:
        print(json.dumps({"ms_per_update": out, "updates": args.updates, "repeats": args.repeats}))
    else:
        for c, ms in out.items():
            print(f"{c}: {ms:.2f} ms per update (median of {args.repeats} x {args.updates})")


if __name__ == "__main__":
    main()
