"""What ops see: Prometheus metrics, optional tracing, request ids and log lines that cannot be
forged."""
