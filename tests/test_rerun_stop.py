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
