# promtool test rules: the shipped alerts (deploy/prometheus/starnetd-alerts.yml) fire on the
# series they are meant for, and stay quiet otherwise. Run by tests/dashboard/test_dashboard.py.
rule_files:
  - ../../deploy/prometheus/starnetd-alerts.yml
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      - series: 'starnetd_internal_errors_total{daemon="a"}'
        values: '0 0 0 1 1'
      - series: 'starnetd_internal_errors_total{daemon="b"}'
        values: '0 0 0 0 0'
      - series: 'starnetd_frames_received_total{daemon="a"}'
        values: '0+100x30'
      - series: 'starnetd_frames_rejected_total{daemon="a",reason="bad_value"}'
        values: '0+10x30'
      - series: 'starnetd_frames_received_total{daemon="b"}'
        values: '0+100x30'
      - series: 'starnetd_frames_rejected_total{daemon="b",reason="bad_value"}'
        values: '0+1x30'
      - series: 'starnetd_up{daemon="a"}'
        values: '1 1 0 0 0 0'
      - series: 'starnetd_dashboard_daemons'
        values: '2 2 2 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 4m
        alertname: StarnetdInternalErrors
        exp_alerts:
          - exp_labels: {severity: critical, daemon: a}
            exp_annotations:
              summary: "starnetd a hit an internal error (its log says where)"
      - eval_time: 20m  # 10 % refused by a, 1 % by b, for over 10 minutes
        alertname: StarnetdFramesRejected
        exp_alerts:
          - exp_labels: {severity: warning, daemon: a}
            exp_annotations:
              summary: "starnetd a refuses over 5 % of its frames (by reason: starnetd_frames_rejected_total)"
      - eval_time: 5m
        alertname: StarnetdStatusUnanswered
        exp_alerts:
          - exp_labels: {severity: critical, daemon: a}
            exp_annotations:
              summary: "starnetd a is alive but does not answer its status"
      - eval_time: 4m  # gone a minute: not yet
        alertname: StarnetdDaemonGone
        exp_alerts: []
      - eval_time: 9m
        alertname: StarnetdDaemonGone
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "1 starnetd daemon(s) fewer than in the last 15 minutes"
