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
        values: '1 1 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0'
      - series: 'starnetd_up{daemon="b"}'  # its token goes after 2 minutes
        values: '1 1 1 stale'
      - series: 'starnetd_dashboard_daemons'
        values: '2 2 2 1x30'
      - series: 'starnetd_scene_tracks{scene="cam/1"}'  # its tracker stops after 3 minutes
        values: '5 5 5 5 stale'
      - series: 'starnetd_scene_tracks{scene="cam/2"}'
        values: '7x30'
      - series: 'starnetd_worker_inbox_frames{daemon="a",worker="0"}'
        values: '0 4000x10'
      - series: 'starnetd_worker_inbox_frames{daemon="a",worker="1"}'
        values: '0x10'
      - series: 'starnetd_worker_inbox_capacity_frames{daemon="a",worker="0"}'
        values: '4096x10'
      - series: 'starnetd_worker_inbox_capacity_frames{daemon="a",worker="1"}'
        values: '4096x10'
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
      - eval_time: 25m  # and still, long after
        alertname: StarnetdDaemonGone
        exp_alerts:
          - exp_labels: {severity: critical, daemon: b}
            exp_annotations:
              summary: "starnetd b has gone"
      - eval_time: 25m  # one daemon is left
        alertname: StarnetdNoDaemons
        exp_alerts: []
      - eval_time: 4m  # silent a minute: not yet
        alertname: StarnetdSceneSilent
        exp_alerts: []
      - eval_time: 10m
        alertname: StarnetdSceneSilent
        exp_alerts:
          - exp_labels: {severity: warning, scene: cam/1}
            exp_annotations:
              summary: "scene cam/1 has had no prediction for over 30 s"
      - eval_time: 5m  # one worker's inbox is full, the daemon's total half empty
        alertname: StarnetdInboxFilling
        exp_alerts:
          - exp_labels: {severity: warning, daemon: a}
            exp_annotations:
              summary: "a worker of starnetd a has its inbox over half full: it does not keep up"
  - interval: 1m
    input_series:  # the whole fleet goes: its series with it
      - series: 'starnetd_up{daemon="a"}'
        values: '1 1 stale'
      - series: 'starnetd_dashboard_daemons'
        values: '1 1 0x40'
    alert_rule_test:
      - eval_time: 40m
        alertname: StarnetdNoDaemons
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "no starnetd daemon is alive"
