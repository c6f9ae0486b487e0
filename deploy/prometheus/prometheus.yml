# Prometheus scraping a starnetd fleet through its dashboard (README, "Metrics").
#   starnetd dashboard --http 0.0.0.0:8080 --connect tcp/<router>:7447 --mode client
# The dashboard polls every daemon's status over Zenoh and renders the latest poll on /metrics,
# one series per daemon with its instance name as the `daemon` label: one target for the fleet.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - starnetd-alerts.yml

scrape_configs:
  - job_name: starnetd
    metrics_path: /metrics
    static_configs:
      # the dashboard's --http address; a name other than an IP address or localhost must be
      # one it is given with --allowed-host (it refuses other Host headers: DNS rebinding)
      - targets: ["localhost:8080"]
