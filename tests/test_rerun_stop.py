"""Issue 37 (the stop hang): with --rerun-connect to a viewer that is not there, the daemon
logs that it streams there, and SIGTERM ends it (exit 0) within the sink's bounded close.  On
0.4 the stop never returned (a flush without a bound; a second SIGTERM ignored)."""
import subprocess
import time

from edge_runtime.commands.launch import daemon, free_port


def test_a_stop_with_no_viewer_listening_ends_in_bounded_time():
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    proc = daemon("rd-exp-recurrent", "--rerun-connect", url, daemon_id="nv", timeout=60,
                  stderr=subprocess.PIPE)  # serving (the SDK waited at start)
    t0 = time.monotonic()
    rc = proc.stop(timeout=30)
    took = time.monotonic() - t0
    err = proc.stderr_text()
    assert rc == 0 and took < 30, (rc, took, err[-500:])
    assert "Rerun: streaming to" in err and url in err


def test_the_estimates_source_is_logged_as_source_not_health(tmp_path):
    """Issue 37: the entity `health` held which observer an estimate came from (0 neural, 1 PDE)."""
    import collections

    from rerun.chunk import RrdReader

    from edge_runtime.core.model import read_model
    from edge_runtime.operations.rerun_sink import RerunSink

    info = read_model("rd-exp-recurrent")
    sink = RerunSink(info, str(tmp_path / "s.rrd"))
    state = info.initial_estimate()
    for k in range(1, 6):
        sink.estimate("p", k, k * info.h, state, 1e-4, k % 2)
        sink.monitor("p", k, k * info.h, 0.01, k % 2, state, state)
    sink.close()
    rows = collections.Counter()
    for chunk in RrdReader(str(tmp_path / "s.rrd")).stream().collect().stream():
        rows[str(chunk.entity_path)] += chunk.num_rows
    assert rows["/plants/p/source"] == 5 and "/plants/p/health" not in rows


def test_a_recording_is_written_in_chunks_of_hundreds_of_rows(tmp_path, monkeypatch):
    """Issue 37: a daemon's recording was thousands of chunks of a few rows (`rrd optimize`
    shrank it 2.7x).  The sink's batcher (`BATCH_FLUSH_S`, `BATCH_ROWS`) makes chunks of
    hundreds of rows: fewer chunks and a smaller file than the SDK's default batching of the
    same frames (at least 1.5x the rows per chunk)."""
    import numpy as np
    import rerun as rr
    from rerun.chunk import RrdReader

    from edge_runtime.core.model import read_model
    from edge_runtime.operations import rerun_sink

    info = read_model("rd-exp-recurrent")

    def record(path):
        sink = rerun_sink.RerunSink(info, save=str(path))
        state = np.zeros((info.nx, 1), np.float32)
        for k in range(1, 601):
            for p in ("a", "b"):
                sink.measurement(p, k, k * info.h, np.array([0.1]))
                sink.truth_frame(p, k, k * info.h, state)
                sink.estimate(p, k, k * info.h, state, 1e-3)
            time.sleep(info.h)
        sink.close()
        rows = [c.num_rows for c in RrdReader(str(path)).stream()]
        return len(rows), sum(rows), path.stat().st_size
    ours = record(tmp_path / "ours.rrd")
    made = rr.RecordingStream
    monkeypatch.setattr(rr, "RecordingStream", lambda app_id, batcher_config=None, **kw: made(app_id, **kw))
    default = record(tmp_path / "default.rrd")
    # (a loaded machine may not drain every entry within the sink's bounded close: compare the shape)
    assert min(ours[1], default[1]) > 1000
    per_chunk = [rows / chunks for chunks, rows, _ in (ours, default)]
    per_row = [size / rows for _, rows, size in (ours, default)]
    # (2.5-3.6x on a quiet machine; 1.96x with two training runs and the test suite on 2 cores)
    assert per_chunk[0] > 1.5 * per_chunk[1] and per_row[0] < per_row[1], (ours, default)


def test_profiles_are_plots_over_x_not_a_spatial_view(tmp_path):
    """Issue 37: profiles were 2-D line strips in a spatial view, whose equal axis scaling drew
    rd-exp's field (hundreds over x in [0, 1]) as a vertical line.  They are bar charts over
    the grid (`abscissa` x, one colour per observer) in plot views."""
    import numpy as np
    import rerun as rr

    from edge_runtime.core.model import read_model
    from edge_runtime.operations.rerun_sink import PROFILE_COLORS, RerunSink

    info = read_model("arz-recurrent")
    sink = RerunSink(info, save=str(tmp_path / "p.rrd"))
    logged = []
    sink.rec.log = lambda path, item, **kw: logged.append((path, item))
    state = np.random.default_rng(0).random((info.nx, 2)).astype(np.float32)
    sink._profiles("plants/p/pde", state)
    sink.close()
    assert [p for p, _ in logged] == ["plants/p/pde/rho", "plants/p/pde/v"]
    for _, item in logged:
        assert isinstance(item, rr.BarChart)
    assert set(PROFILE_COLORS) == {"truth", "estimate", "neural", "pde"}
    import rerun.blueprint as rrb

    def views(node):  # every view of the blueprint's containers: (class name, name)
        if isinstance(node, rrb.View):
            return [(type(node).__name__, str(node.name))]
        return [v for c in node.contents for v in views(c)]
    found = views(sink._blueprint().root_container)
    kinds = {k for k, _ in found}
    assert "BarChartView" in kinds and "Spatial2DView" not in kinds, found
    names = " ".join(n for _, n in found)
    assert "rho over x" in names and "v over x" in names and "latency" in names and "measurements y" in names
