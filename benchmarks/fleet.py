"""Fleet step cost: one frame for B plants at once, per plant-frame, for the neural recurrent
observer (one batched onnxruntime call), the classical observer batched across plants
(`Classical.push_batch`: sim's operators over the group) and the classical observer plant by
plant, measured in one run.

    python benchmarks/fleet.py [--models rd-exp-recurrent,rd-pt-recurrent,arz-recurrent] [--plants 1,64,1024]
"""
from __future__ import annotations

import argparse
import time


from edge_runtime.core.model import read_model
from edge_runtime.core.observers import Classical, make_observer, push_many
from sim.generate import generate


def per_plant_frame_us(step, n_plants, frames):
    step()  # warm: propagators, the first stream
    t = time.perf_counter()
    for _ in range(frames):
        step()
    return (time.perf_counter() - t) / frames / n_plants * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="rd-exp-recurrent,rd-pt-recurrent,arz-recurrent")
    ap.add_argument("--plants", default="1,64,1024")
    args = ap.parse_args()
    print("| model | plants | neural batched (us/plant-frame) | classical batched | classical plant by plant | "
          "neural / classical batched |")
    print("|---|---|---|---|---|---|")
    for name in args.models.split(","):
        info = read_model(name)
        ds = generate(info.benchmark, 8, seed=9, variant=info.meta["variant"], progress=False)
        warm = Classical(info)  # one pass over the horizon: the shared propagators are built before timing
        for k in range(1, len(ds.t)):
            warm.push(ds.y[0, k])
        for b in [int(p) for p in args.plants.split(",")]:
            ys = [ds.y[i % ds.n, 1] for i in range(b)]
            frames = max(3, min(50, 2000 // b))
            neural = [make_observer(info) for _ in range(b)]
            runner = neural[0].runner
            for o in neural:
                o.runner = runner  # one session for the fleet, as in the daemon
            classical_b = [Classical(info) for _ in range(b)]
            classical_1 = [Classical(info) for _ in range(b)]
            # each observer restarts within the horizon, so every step is a step the plant would take
            def restart(obs):
                if obs[0].frame >= info.horizon_frames:
                    for o in obs:
                        o.reset()
            t_nn = per_plant_frame_us(lambda: push_many(neural, ys), b, frames)
            t_cb = per_plant_frame_us(lambda: (restart(classical_b), push_many(classical_b, ys)), b, frames)
            t_c1 = per_plant_frame_us(lambda: (restart(classical_1), [o.push(y) for o, y in zip(classical_1, ys)]), b,
                                      max(2, frames // 4))
            print(f"| {name} | {b} | {t_nn:.1f} | {t_cb:.1f} | {t_c1:.1f} | {t_nn / t_cb:.2f} |", flush=True)


if __name__ == "__main__":
    main()
