"""Times sb3-contrib's TQC gradient steps (run with a Python that has sb3-contrib installed).

Prints one JSON line: milliseconds per gradient step for each repetition. Used by
benchmarks/tqc_speed.py; never imported by stqe.
"""

from __future__ import annotations

import json
import sys
import time

import torch
from sb3_contrib import TQC


def main() -> None:
    threads, reps, iters, critics, hidden = (
        int(sys.argv[1]),
        int(sys.argv[2]),
        int(sys.argv[3]),
        int(sys.argv[4]),
        [int(h) for h in sys.argv[5].split(",")],
    )
    torch.set_num_threads(threads)
    model = TQC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=10**9,
        batch_size=256,
        seed=0,
        device="cpu",
        top_quantiles_to_drop_per_net=2,
        policy_kwargs=dict(n_critics=critics, n_quantiles=25, net_arch=hidden),
    )
    model.learn(total_timesteps=1000)  # fills the buffer, no training (learning_starts)
    model.train(gradient_steps=5, batch_size=256)  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        model.train(gradient_steps=iters, batch_size=256)
        times.append((time.perf_counter() - t) / iters * 1e3)
    print(json.dumps(times))


if __name__ == "__main__":
    main()
