# Alert and recording rules for edge-observer daemons (`run --metrics HOST:PORT`), scraped by a
# job named edge-observer (docs/install.md, "Metrics").  Checked by `promtool check rules` and
# `promtool test rules packaging/prometheus/edge-observer-rules.test.yml` (tests/test_prometheus_rules.py).
# Every alert compares against a threshold, so a healthy fleet's 0-valued series never fire.
groups:
  - name: edge-observer-recording
    rules:
      - record: edge_observer:latency_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (instance, le) (rate(edge_observer_latency_seconds_bucket[5m])))
      - record: edge_observer:frames_rejected:rate5m
        expr: sum by (instance) (rate(edge_observer_frames_rejected_total[5m]))
      - record: edge_observer:estimates_late:ratio5m
        expr: >
          sum by (instance) (rate(edge_observer_estimates_late_total[5m]))
          / clamp_min(sum by (instance) (rate(edge_observer_estimates_published_total[5m])), 1e-9)

  - name: edge-observer-alerts
    rules:
      - alert: EdgeObserverDown
        expr: up{job="edge-observer"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "edge-observer daemon {{ $labels.instance }} does not answer its scrape"

      - alert: EdgeObserverPlantsUnhealthy
        # waiting (before a plant's first frame) is not a fault; every other state but ok is
        expr: sum by (instance) (edge_observer_plants{health!~"ok|waiting"}) > 0
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value }} plants of {{ $labels.instance }} are not ok (stale, late, fallback, degraded, contested)"

      - alert: EdgeObserverFramesRejected
        expr: edge_observer:frames_rejected:rate5m > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }} rejects {{ $value | humanize }} measurement frames/s (see frames_rejected_total by reason)"

      - alert: EdgeObserverLatencyOverFrameInterval
        # arrival to publication, p99 over 5 minutes, against the plants' own frame interval
        expr: edge_observer:latency_seconds:p99_5m > on (instance) edge_observer_frame_interval_seconds
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: p99 latency {{ $value | humanizeDuration }} is over the frame interval"

      - alert: EdgeObserverEstimatesLate
        # the daemon's own judgement (--deadline, --late-threshold's default 0.1) over 5 minutes
        expr: edge_observer:estimates_late:ratio5m > 0.1
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanizePercentage }} of the estimates come after their deadline"
