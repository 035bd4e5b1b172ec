# Recording rules: the fleet-level series the dashboard and the alerts read.
groups:
  - name: insight-recording
    interval: 5s
    rules:
      # Steps scored per second, fleet-wide.
      - record: insight:steps_scored:rate5m
        expr: sum(rate(insight_steps_scored_total[5m]))
      # Help triggers per second by reason (model / decode_failure / fail_safe).
      - record: insight:help_triggers:rate5m
        expr: sum by (reason) (rate(insight_help_triggers_total[5m]))
      # Fleet help-trigger rate: triggers / steps.
      - record: insight:help_trigger_ratio:rate5m
        expr: (sum(rate(insight_help_triggers_total[5m])) or vector(0)) / sum(rate(insight_steps_scored_total[5m]))
      # The same per reason.
      - record: insight:help_trigger_ratio_by_reason:rate5m
        expr: >-
          sum by (reason) (rate(insight_help_triggers_total[5m]))
          / ignoring (reason) group_left sum(rate(insight_steps_scored_total[5m]))
      # Score latency (request received to reply sent), fleet-wide quantiles.
      - record: insight:score_duration_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (le) (rate(insight_score_duration_seconds_bucket[5m])))
      - record: insight:score_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (le) (rate(insight_score_duration_seconds_bucket[5m])))
      # Share of requests refused (overload, bad input, ...) among all requests.
      - record: insight:requests_rejected_ratio:rate5m
        expr: >-
          (sum(rate(insight_requests_rejected_total[5m])) or vector(0))
          / ((sum(rate(insight_requests_rejected_total[5m])) or vector(0)) + sum(rate(insight_steps_scored_total[5m])))
