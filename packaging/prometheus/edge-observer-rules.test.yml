# `promtool test rules` cases: a healthy daemon (no alert fires) and a failing one (each fires).
rule_files:
  - edge-observer-rules.yml
evaluation_interval: 1m
tests:
  - name: a healthy daemon is quiet
    interval: 1m
    input_series:
      - series: 'up{job="edge-observer", instance="a:9464"}'
        values: '1x20'
      - series: 'edge_observer_plants{instance="a:9464", health="ok"}'
        values: '8x20'
      - series: 'edge_observer_plants{instance="a:9464", health="stale"}'
        values: '0x20'
      - series: 'edge_observer_plants{instance="a:9464", health="waiting"}'
        values: '2x20'
      - series: 'edge_observer_frames_rejected_total{instance="a:9464", reason="checksum"}'
        values: '0x20'
      - series: 'edge_observer_estimates_published_total{instance="a:9464"}'
        values: '0+48000x20'
      - series: 'edge_observer_estimates_late_total{instance="a:9464"}'
        values: '0+10x20'
      - series: 'edge_observer_frame_interval_seconds{instance="a:9464"}'
        values: '0.00125x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="a:9464", le="0.0005"}'
        values: '0+47000x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="a:9464", le="0.00125"}'
        values: '0+48000x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="a:9464", le="+Inf"}'
        values: '0+48000x20'
    alert_rule_test:
      - {eval_time: 15m, alertname: EdgeObserverDown, exp_alerts: []}
      - {eval_time: 15m, alertname: EdgeObserverPlantsUnhealthy, exp_alerts: []}
      - {eval_time: 15m, alertname: EdgeObserverFramesRejected, exp_alerts: []}
      - {eval_time: 15m, alertname: EdgeObserverLatencyOverFrameInterval, exp_alerts: []}
      - {eval_time: 15m, alertname: EdgeObserverEstimatesLate, exp_alerts: []}

  - name: a failing daemon fires each alert
    interval: 1m
    input_series:
      - series: 'up{job="edge-observer", instance="b:9464"}'
        values: '1 1 1 0x17'
      - series: 'edge_observer_plants{instance="b:9464", health="stale"}'
        values: '3x20'
      - series: 'edge_observer_frames_rejected_total{instance="b:9464", reason="checksum"}'
        values: '0+600x20'
      - series: 'edge_observer_estimates_published_total{instance="b:9464"}'
        values: '0+48000x20'
      - series: 'edge_observer_estimates_late_total{instance="b:9464"}'
        values: '0+24000x20'
      - series: 'edge_observer_frame_interval_seconds{instance="b:9464"}'
        values: '0.00125x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="b:9464", le="0.00125"}'
        values: '0+24000x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="b:9464", le="0.01"}'
        values: '0+40000x20'
      - series: 'edge_observer_latency_seconds_bucket{instance="b:9464", le="+Inf"}'
        values: '0+48000x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: EdgeObserverDown
        exp_alerts:
          - exp_labels: {severity: critical, job: edge-observer, instance: "b:9464"}
            exp_annotations: {summary: "edge-observer daemon b:9464 does not answer its scrape"}
      - eval_time: 15m
        alertname: EdgeObserverPlantsUnhealthy
        exp_alerts:
          - exp_labels: {severity: warning, instance: "b:9464"}
            exp_annotations: {summary: "3 plants of b:9464 are not ok (stale, late, fallback, degraded, contested)"}
      - eval_time: 15m
        alertname: EdgeObserverFramesRejected
        exp_alerts:
          - exp_labels: {severity: warning, instance: "b:9464"}
            exp_annotations: {summary: "b:9464 rejects 10 measurement frames/s (see frames_rejected_total by reason)"}
      - eval_time: 15m
        alertname: EdgeObserverEstimatesLate
        exp_alerts:
          - exp_labels: {severity: warning, instance: "b:9464"}
            exp_annotations: {summary: "b:9464: 50% of the estimates come after their deadline"}
      - eval_time: 15m
        alertname: EdgeObserverLatencyOverFrameInterval
        exp_alerts:
          - exp_labels: {severity: warning, instance: "b:9464"}
            exp_annotations: {summary: "b:9464: p99 latency 10ms is over the frame interval"}
