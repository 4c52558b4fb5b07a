"""What an operator runs beside it: Prometheus metrics, systemd notification, the Rerun sink, recording, fallback episodes and watch."""
