"""The lightweight runtime: the `edge-observer` daemon (numpy, onnxruntime, zenoh, rerun).

Never imports torch, `train` or `export` (the tests run the CLI with them made unimportable).
"""


def open_observer(model: str | None = None, backend: str = "onnx", hop: int | None = None, threads: int = 1):
    """One plant's observer in your own Python loop (docs/own-loop.md), the daemon's own class:

        obs = open_observer("rd-exp-recurrent")    # a shipped name or an .onnx path
        for y in measurements:                     # y: the frame's values [M] (+ inputs, closed loop)
            for estimate in obs.push(y):           # [nx, S]; a feed-forward model releases a window's
                ...                                #   worth at once, a recurrent one every frame
        obs.reset()                                # a new run (or obs.reset(state [nx, S]))
        obs.info                                   # the model's contract: nx, x, h, state_names, ...

    `model` defaults to the recurrent model of `sim.DEFAULT_BENCHMARK` (rd-exp-recurrent).
    `backend`: "onnx", or "classical" (sim's PDE observer of the model's benchmark); `hop`:
    feed-forward, frames a window advances.  Public and stable from 0.5 on.  (Imports here, not
    at the top: `import edge_runtime` must stay light, and one_blas_thread must come before numpy.)
    """
    from edge_runtime.core.model import read_model
    from edge_runtime.core.observers import make_observer
    from sim import DEFAULT_BENCHMARK

    return make_observer(read_model(model or f"{DEFAULT_BENCHMARK}-recurrent"), backend, hop, threads=threads)
