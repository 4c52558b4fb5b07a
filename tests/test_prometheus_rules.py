"""Issue 37: the shipped Prometheus rules (packaging/prometheus/) pass promtool's own check and
unit tests, a firing and a quiet case, and the quiet case catches 0.4's documented alert (which
fired on a healthy fleet's 0-valued series); the metrics every rule needs are exported from the
first scrape (build info, the frame interval, every rejection reason at 0)."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, generate_latest

from edge_runtime.core.channel import REJECT_REASONS
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.model import read_model
from edge_runtime.operations.prometheus import DaemonCollector
from edge_runtime.testing.inprocess import InProcessDaemon

RULES = Path(__file__).parents[1] / "packaging" / "prometheus"
# on PATH, or where `make promtool` puts it (the venv's bin, beside this interpreter)
PROMTOOL = shutil.which("promtool") or shutil.which("promtool", path=str(Path(sys.executable).parent))
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason="promtool not available (make test fetches it where "
                                    "apt-get can)")


def promtool(*args, cwd=RULES):
    return subprocess.run([PROMTOOL, *args], cwd=cwd, capture_output=True, text=True, timeout=60)


@needs_promtool
def test_the_rules_pass_promtools_check_and_unit_tests():
    check = promtool("check", "rules", "edge-observer-rules.yml")
    assert check.returncode == 0, check.stdout + check.stderr
    unit = promtool("test", "rules", "edge-observer-rules.test.yml")
    assert unit.returncode == 0, unit.stdout + unit.stderr


@needs_promtool
def test_the_quiet_case_catches_an_alert_without_a_threshold(tmp_path):
    for name in ("edge-observer-rules.yml", "edge-observer-rules.test.yml"):
        shutil.copy(RULES / name, tmp_path / name)
    rules = tmp_path / "edge-observer-rules.yml"
    text = rules.read_text()
    old = 'expr: sum by (instance) (edge_observer_plants{health!~"ok|waiting"}) > 0'
    assert old in text
    rules.write_text(text.replace(old, 'expr: edge_observer_plants{health!="ok"}'))  # 0.4's docs
    unit = promtool("test", "rules", "edge-observer-rules.test.yml", cwd=tmp_path)
    assert unit.returncode != 0 and "EdgeObserverPlantsUnhealthy" in unit.stdout + unit.stderr


def test_every_metric_the_rules_need_is_there_from_the_first_scrape():
    info = read_model("rd-exp-recurrent")
    d = InProcessDaemon(info, DaemonConfig(daemon_id="m"))
    registry = CollectorRegistry(auto_describe=False)
    registry.register(DaemonCollector(d.daemon))
    text = generate_latest(registry).decode()
    assert 'edge_observer_build_info{status_version="2",version="' in text
    assert f"edge_observer_frame_interval_seconds {info.h}" in text
    for reason in REJECT_REASONS:  # before any rejection: rate() works from the start
        assert f'edge_observer_frames_rejected_total{{reason="{reason}"}} 0.0' in text
    rules = (RULES / "edge-observer-rules.yml").read_text()
    for name in ("edge_observer_plants", "edge_observer_frames_rejected_total", "edge_observer_latency_seconds_bucket",
                 "edge_observer_frame_interval_seconds", "edge_observer_estimates_late_total",
                 "edge_observer_estimates_published_total"):
        assert name in rules and name.removesuffix("_bucket") in text
