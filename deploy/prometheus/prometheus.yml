# Prometheus scraping ursa (issue 20). `/metrics` needs no token; keep it off the public
# network with the rest of the plant's monitoring. One target per ursa replica.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: ursa
    metrics_path: /metrics
    # With --tls-cert/--tls-key on the HTTP listener:
    # scheme: https
    # tls_config: { ca_file: /etc/prometheus/ursa-ca.pem }
    static_configs:
      - targets: ["127.0.0.1:8080"]
        labels:
          cell: "cell-3"

rule_files:
  - ursa-alerts.yml
