# Alerts on ursa's metrics: adjust the thresholds to the cell.
groups:
  - name: ursa
    rules:
      - alert: UrsaDown
        expr: up{job="ursa"} == 0
        for: 1m
        annotations:
          summary: "ursa {{ $labels.instance }} does not answer /metrics"
      - alert: UrsaServerErrors
        expr: sum by (instance) (rate(ursa_http_requests_total{status=~"5.."}[5m])) > 0.1
        for: 5m
        annotations:
          summary: "ursa answers HTTP 5xx ({{ $value | humanize }}/s)"
      - alert: UrsaGrpcErrors
        expr: sum by (instance) (rate(ursa_grpc_requests_total{code=~"Internal|Unavailable|Unknown"}[5m])) > 0.1
        for: 5m
        annotations:
          summary: "ursa's gRPC calls fail ({{ $value | humanize }}/s)"
      - alert: UrsaSlowRequests
        expr: histogram_quantile(0.99, sum by (le) (rate(ursa_http_request_duration_seconds_bucket{route!~".*/events"}[5m]))) > 2.5
        for: 10m
        annotations:
          summary: "p99 HTTP latency above 2.5 s"
      - alert: UrsaJobsPiling
        expr: sum(ursa_jobs{status="queued"}) > 20
        for: 15m
        annotations:
          summary: "{{ $value }} jobs queued for 15 minutes: add workers or replicas"
      - alert: UrsaJobsFailing
        expr: sum(increase(ursa_jobs_ended_total{status="failed"}[1h])) > 3
        annotations:
          summary: "{{ $value }} jobs failed in the last hour"
