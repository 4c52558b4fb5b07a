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
    # issue 37: the step metric's name stuttered; the old one stays, deprecated, for 0.5
    assert "edge_observer_step_seconds_total" in text and "# HELP edge_observer_observer_step_seconds_total deprecated" in text
    rules = (RULES / "edge-observer-rules.yml").read_text()
    for name in ("edge_observer_plants", "edge_observer_frames_rejected_total", "edge_observer_latency_seconds_bucket",
                 "edge_observer_frame_interval_seconds", "edge_observer_estimates_late_total",
                 "edge_observer_estimates_published_total"):
        assert name in rules and name.removesuffix("_bucket") in text


GRAFANA = Path(__file__).parents[1] / "packaging" / "grafana"


def _dashboard_queries() -> list[str]:
    import json

    board = json.loads((GRAFANA / "edge-observer.json").read_text())
    return [t["expr"] for p in board["panels"] for t in p["targets"]]


def test_the_grafana_dashboard_is_its_generators_output_and_reads_metrics_that_exist():
    """Issue 37: no dashboard shipped.  Every panel's query names a series the daemon exports
    from its first scrape or a recording rule of the shipped rules."""
    import json
    import re
    import runpy

    made = runpy.run_path(str(GRAFANA / "make_dashboard.py"))["dashboard"]()
    assert json.loads((GRAFANA / "edge-observer.json").read_text()) == made  # regenerate: make_dashboard.py
    d = InProcessDaemon(read_model("rd-exp-recurrent"), DaemonConfig(daemon_id="g"))
    registry = CollectorRegistry(auto_describe=False)
    registry.register(DaemonCollector(d.daemon))
    exported = set(re.findall(r"^# TYPE (\S+) ", generate_latest(registry).decode(), re.M))
    recorded = set(re.findall(r"record: (\S+)", (RULES / "edge-observer-rules.yml").read_text()))
    queries = _dashboard_queries()
    assert len(queries) >= 8
    for q in queries:
        for name in re.findall(r"edge_observer[:\w]*", q):
            base = re.sub(r"_(bucket|sum|count)$", "", name)
            assert name in recorded or base in exported, (name, q)


@needs_promtool
def test_every_dashboard_query_is_valid_promql(tmp_path):
    import json

    rules = {"groups": [{"name": "dashboard", "rules": [
        {"record": f"dashboard:panel_{i}", "expr": q.replace("$instance", ".*")}
        for i, q in enumerate(_dashboard_queries())]}]}
    (tmp_path / "dashboard-rules.yml").write_text(json.dumps(rules))  # JSON is YAML
    check = promtool("check", "rules", "dashboard-rules.yml", cwd=tmp_path)
    assert check.returncode == 0, check.stdout + check.stderr
    (tmp_path / "broken.yml").write_text(json.dumps({"groups": [{"name": "x", "rules": [
        {"record": "x:y", "expr": "sum by (instance (rate(edge_observer_estimates_published_total[1m]))"}]}]}))
    assert promtool("check", "rules", "broken.yml", cwd=tmp_path).returncode != 0  # the check can fail
