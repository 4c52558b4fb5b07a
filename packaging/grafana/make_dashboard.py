"""Writes packaging/grafana/edge-observer.json, the Grafana dashboard of a fleet of daemons
scraped by Prometheus (job edge-observer), from the panel table below: one row a panel.

    python packaging/grafana/make_dashboard.py        (tests/test_prometheus_rules.py checks the file
                                                      is this script's output and every query with promtool)

Import it in Grafana (Dashboards > New > Import) and pick the Prometheus data source; the
`instance` variable selects daemons.  The recording rules of
packaging/prometheus/edge-observer-rules.yml must be loaded (the p99 panel reads one).
"""
from __future__ import annotations

import json
from pathlib import Path

SEL = 'instance=~"$instance"'
# (title, unit, [(PromQL, legend)], width): a time-series panel each, two to a row
PANELS = [
    ("Estimates published /s", "ops", [(f"sum by (instance) (rate(edge_observer_estimates_published_total{{{SEL}}}[1m]))",
                                        "{{instance}}")], 12),
    ("Latency p99 (arrival to publication) against the frame interval", "s",
     [(f"edge_observer:latency_seconds:p99_5m{{{SEL}}}", "p99 {{instance}}"),
      (f"edge_observer_frame_interval_seconds{{{SEL}}}", "frame interval {{instance}}")], 12),
    ("Plants by health", "short", [(f"sum by (health) (edge_observer_plants{{{SEL}}})", "{{health}}")], 12),
    ("Frames rejected /s, by reason", "ops",
     [(f"sum by (reason) (rate(edge_observer_frames_rejected_total{{{SEL}}}[5m]))", "{{reason}}")], 12),
    ("Estimates after their deadline (share)", "percentunit", [(f"edge_observer:estimates_late:ratio5m{{{SEL}}}",
                                                                "{{instance}}")], 12),
    ("Frames dropped under overload /s", "ops",
     [(f"sum by (instance) (rate(edge_observer_frames_dropped_overload_total{{{SEL}}}[5m]))", "{{instance}}")], 12),
    ("Observer step time per estimate", "s",
     [(f"sum by (instance) (rate(edge_observer_step_seconds_total{{{SEL}}}[5m])) / clamp_min(sum by "
       f"(instance) (rate(edge_observer_estimates_published_total{{{SEL}}}[5m])), 1e-9)", "{{instance}}")], 12),
    ("Model generation (swaps)", "short", [(f"edge_observer_model_generation{{{SEL}}}", "{{instance}}")], 12),
]


def dashboard() -> dict:
    panels = []
    for i, (title, unit, queries, width) in enumerate(PANELS):
        panels.append({
            "id": i + 1, "type": "timeseries", "title": title,
            "datasource": {"type": "prometheus", "uid": "${datasource}"},
            "gridPos": {"h": 8, "w": width, "x": (i % 2) * 12, "y": (i // 2) * 8},
            "fieldConfig": {"defaults": {"unit": unit}, "overrides": []},
            "targets": [{"refId": chr(ord("A") + j), "expr": q, "legendFormat": legend,
                         "datasource": {"type": "prometheus", "uid": "${datasource}"}} for j, (q, legend) in enumerate(queries)],
        })
    return {
        "title": "edge-observer", "uid": "edge-observer", "schemaVersion": 39, "version": 1, "editable": True,
        "time": {"from": "now-1h", "to": "now"}, "refresh": "10s", "tags": ["edge-observer"],
        "templating": {"list": [
            {"name": "datasource", "type": "datasource", "query": "prometheus", "label": "Prometheus"},
            {"name": "instance", "type": "query", "label": "daemon", "multi": True, "includeAll": True,
             "datasource": {"type": "prometheus", "uid": "${datasource}"},
             "query": "label_values(edge_observer_build_info, instance)", "refresh": 2}]},
        "panels": panels,
    }


PATH = Path(__file__).with_name("edge-observer.json")

if __name__ == "__main__":
    PATH.write_text(json.dumps(dashboard(), indent=1) + "\n")
    print(f"wrote {PATH}: {len(PANELS)} panels")
