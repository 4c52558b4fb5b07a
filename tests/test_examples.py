"""Issue 37: the scripts in examples/ run as docs/own-loop.md says: the observer in your own loop,
your own sensor feeding a daemon, your own consumer decoding its estimates from the documented
frame layout alone."""
import re
import subprocess
import sys
from pathlib import Path


from edge_runtime.commands.launch import daemon

EXAMPLES = Path(__file__).parents[1] / "examples"


def script(name, *args, **kw):
    return subprocess.Popen([sys.executable, str(EXAMPLES / name), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_the_observer_in_your_own_loop():
    p = script("in_process.py", "--seed", "5")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    pde = float(re.search(r"against the PDE observer ([0-9.e+-]+)", out).group(1))
    assert 100 == int(re.search(r": (\d+) estimates", out).group(1)) and pde < 0.05


def test_your_own_sensor_and_consumer_around_a_daemon():
    d = daemon("rd-exp-recurrent", "--stale-after", "60", daemon_id="ex")
    endpoint = d.endpoint
    try:
        consumer = script("own_consumer.py", "-e", endpoint, "--plant", "tank", "--count", "50")
        sensor = script("own_sensor.py", "-e", endpoint, "--plant", "tank", "--frames", "400")
        s_out, s_err = sensor.communicate(timeout=120)
        c_out, c_err = consumer.communicate(timeout=60)
    finally:
        d.stop()
    assert sensor.returncode == 0 and "sent 400 frames" in s_out, s_err
    assert consumer.returncode == 0, c_err
    lines = [x for x in c_out.splitlines() if x.startswith("edge-observer/tank/estimate seq ")]
    assert len(lines) == 50 and "101 values" in lines[0] and "(neural observer)" in lines[0]
    seqs = [int(x.split()[2]) for x in lines]
    assert seqs == sorted(seqs)
