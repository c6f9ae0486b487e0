# Alerts on a starnetd fleet's metrics (README, "Metrics"). Thresholds are starting points:
# tick_latency's assumes the default 0.4 s tick (dt); the rejection ratio, a tracker that sends
# well-formed frames. tests/dashboard checks this file with promtool (check rules, test rules).
groups:
  - name: starnetd
    rules:
      - alert: StarnetdDashboardBlind
        # the dashboard has not seen the fleet (its polls failed, or its session has no
        # router or peer), or it is not scraped: every other rule below is then blind
        expr: starnetd_dashboard_poll_age_seconds > 30 or up{job="starnetd"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "the starnetd dashboard has not seen the fleet for over 30 s, or is down"

      - alert: StarnetdNoDaemons
        # the whole fleet is down (or unreachable): no daemon series left for the rules below
        expr: starnetd_dashboard_daemons == 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "no starnetd daemon is alive"

      - alert: StarnetdDaemonGone
        # a daemon seen in the last hour whose liveliness token is gone (a deliberate
        # scale-down fires too, for the rest of that hour: silence it)
        expr: max_over_time(starnetd_up[1h]) unless starnetd_up
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "starnetd {{ $labels.daemon }} has gone"

      - alert: StarnetdStatusUnanswered
        # its liveliness token is up but it does not answer status: hung, or its ACL denies it
        expr: starnetd_up == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "starnetd {{ $labels.daemon }} is alive but does not answer its status"

      - alert: StarnetdInternalErrors
        expr: increase(starnetd_internal_errors_total[10m]) > 0
        labels: {severity: critical}
        annotations:
          summary: "starnetd {{ $labels.daemon }} hit an internal error (its log says where)"

      - alert: StarnetdFramesRejected
        expr: |
          sum by (daemon) (rate(starnetd_frames_rejected_total[5m]))
            / sum by (daemon) (rate(starnetd_frames_received_total[5m])) > 0.05
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "starnetd {{ $labels.daemon }} refuses over 5 % of its frames (by reason: starnetd_frames_rejected_total)"

      - alert: StarnetdTicksSlow
        # p99 of a tick over half the default tick period: frames begin to wait
        expr: starnetd_tick_latency_seconds{percentile="99"} > 0.2
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "starnetd {{ $labels.daemon }} ticks take {{ $value }} s at p99"

      - alert: StarnetdInboxFilling
        # per worker: a scene is one worker's, and its inbox fills while the others' are
        # empty; in frames or in bytes, whichever fills first
        expr: |
          max by (daemon) (starnetd_worker_inbox_frames / starnetd_worker_inbox_capacity_frames) > 0.5
            or max by (daemon) (starnetd_worker_inbox_bytes / starnetd_worker_inbox_capacity_bytes) > 0.5
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "a worker of starnetd {{ $labels.daemon }} has its inbox over half full: it does not keep up"

      - alert: StarnetdSceneSilent
        # a scene with predictions in the last hour and none now: its tracker, or the daemon
        # that owns it, stopped (the dashboard drops a scene after 30 s of silence, so its
        # series end; a camera switched off on purpose fires too, for the rest of the hour)
        expr: max_over_time(starnetd_scene_tracks[1h]) unless starnetd_scene_tracks
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "scene {{ $labels.scene }} has had no prediction for over 30 s"

      - alert: StarnetdHandoverTimeouts
        # a fleet member took a scene without its owner's release: the owner died or is cut off
        expr: increase(starnetd_fleet_release_timeouts_total[15m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "starnetd {{ $labels.daemon }} took scenes without their release"

      - alert: StarnetdStatusUnreadable
        expr: starnetd_status_fields_unreadable > 0
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "starnetd {{ $labels.daemon }}'s status has fields the dashboard cannot read (another version?)"
