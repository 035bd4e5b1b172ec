# promtool unit tests: every alert fires on a scenario and clears when it ends.
# Run: promtool test rules deploy/prometheus/tests/alerts_test.yml
rule_files:
  - ../rules/insight-recording.yml
  - ../rules/insight-alerts.yml

evaluation_interval: 1m

tests:
  # Six quiet hours at 1% help triggers, then 20 minutes at 30%, then quiet again.
  - interval: 1m
    input_series:
      - series: 'insight_steps_scored_total{transport="grpc", instance="a"}'
        values: '0+600x480'
      - series: 'insight_help_triggers_total{reason="model", instance="a"}'
        values: '0+6x420 2520+180x20 6120+6x40'
    alert_rule_test:
      - eval_time: 415m
        alertname: InsightHelpTriggerRateSpike
        exp_alerts: []
      - eval_time: 438m
        alertname: InsightHelpTriggerRateSpike
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              description: "The fleet asks for help on 30% of steps over the last 5 minutes, more than three times its average of the previous six hours."
              runbook: "Check insight_help_triggers_total by reason: decode_failure points at the policy server, model at the scene or policy version, fail_safe at the sidecar itself; compare with the last deploy of the policy and of the sidecar's model (insight_model_info)."
              summary: "Help-trigger rate 30% is far above its 6h baseline"
      - eval_time: 470m
        alertname: InsightHelpTriggerRateSpike
        exp_alerts: []

  # Latency: 99% of requests under 1 ms, then 10 minutes where a fifth take 5-10 ms.
  - interval: 1m
    input_series:
      - series: 'insight_score_duration_seconds_bucket{le="0.001", instance="a"}'
        values: '0+990x10 9900+800x10 17900+990x15'
      - series: 'insight_score_duration_seconds_bucket{le="0.005", instance="a"}'
        values: '0+1000x10 10000+800x10 18000+1000x15'
      - series: 'insight_score_duration_seconds_bucket{le="0.01", instance="a"}'
        values: '0+1000x10 10000+1000x10 20000+1000x15'
      - series: 'insight_score_duration_seconds_bucket{le="+Inf", instance="a"}'
        values: '0+1000x10 10000+1000x10 20000+1000x15'
    alert_rule_test:
      - eval_time: 9m
        alertname: InsightScoreLatencyHigh
        exp_alerts: []
      - eval_time: 19m
        alertname: InsightScoreLatencyHigh
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              description: "The 99th percentile of insight_score_duration_seconds over 5 minutes is above 5 ms; robots with tight deadlines fall back to their fail-safe."
              runbook: "Look at insight_queue_depth and insight_batch_size: a full queue means add replicas (the HPA) or robots; a large model time (insight_model_duration_seconds) means CPU throttling or a bigger model."
              summary: "Sidecar p99 score latency 9.75ms breaches the 5 ms objective"
      - eval_time: 34m
        alertname: InsightScoreLatencyHigh
        exp_alerts: []

  # A replica stops answering scrapes for 5 minutes, as deploy/compose.yaml's Prometheus labels it
  # (compose-prometheus.yml: job_name insight-sidecar, static target sidecar:9464).
  - interval: 1m
    input_series:
      - series: 'up{job="insight-sidecar", instance="sidecar:9464"}'
        values: '1 1 0 0 0 0 0 1 1 1'
      # another job's target down at the same time: not this alert's
      - series: 'up{job="node", instance="10.0.0.9:9100"}'
        values: '0x9'
    alert_rule_test:
      - eval_time: 1m
        alertname: InsightSidecarDown
        exp_alerts: []
      - eval_time: 5m
        alertname: InsightSidecarDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-sidecar
              instance: sidecar:9464
            exp_annotations:
              description: "Prometheus could not scrape sidecar:9464 for a minute."
              runbook: "Robots on this replica are on their fail-safe. Check the pod's events and logs (OOM kill, crash loop, failed model load at start)."
              summary: "Sidecar sidecar:9464 is down"
      - eval_time: 8m
        alertname: InsightSidecarDown
        exp_alerts: []

  # The same under the Prometheus Operator (deploy/k8s/servicemonitor.yaml): the job from the
  # Service's app.kubernetes.io/name (jobLabel), namespace/service/pod/container/endpoint added.
  - interval: 1m
    input_series:
      - series: 'up{job="insight-sidecar", namespace="robots", service="insight-sidecar-metrics", endpoint="metrics", pod="insight-sidecar-5f7c9d8b6-x2k4q", container="sidecar", instance="10.0.3.7:9464"}'
        values: '1 1 0 0 0 0 0 1 1 1'
      # another job's target down at the same time: not this alert's
      - series: 'up{job="node", instance="10.0.0.9:9100"}'
        values: '0x9'
    alert_rule_test:
      - eval_time: 1m
        alertname: InsightSidecarDown
        exp_alerts: []
      - eval_time: 5m
        alertname: InsightSidecarDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-sidecar
              namespace: robots
              service: insight-sidecar-metrics
              endpoint: metrics
              pod: insight-sidecar-5f7c9d8b6-x2k4q
              container: sidecar
              instance: 10.0.3.7:9464
            exp_annotations:
              description: "Prometheus could not scrape 10.0.3.7:9464 for a minute."
              runbook: "Robots on this replica are on their fail-safe. Check the pod's events and logs (OOM kill, crash loop, failed model load at start)."
              summary: "Sidecar 10.0.3.7:9464 (pod insight-sidecar-5f7c9d8b6-x2k4q) is down"
      - eval_time: 8m
        alertname: InsightSidecarDown
        exp_alerts: []

  # A ServiceMonitor without jobLabel: the Operator names the job after the Service.
  - interval: 1m
    input_series:
      - series: 'up{job="insight-sidecar-metrics", namespace="robots", service="insight-sidecar-metrics", endpoint="metrics", pod="insight-sidecar-5f7c9d8b6-x2k4q", container="sidecar", instance="10.0.3.7:9464"}'
        values: '1 1 0 0 0 0 0 1 1 1'
      # another job's target down at the same time: not this alert's
      - series: 'up{job="node", instance="10.0.0.9:9100"}'
        values: '0x9'
    alert_rule_test:
      - eval_time: 1m
        alertname: InsightSidecarDown
        exp_alerts: []
      - eval_time: 5m
        alertname: InsightSidecarDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-sidecar-metrics
              namespace: robots
              service: insight-sidecar-metrics
              endpoint: metrics
              pod: insight-sidecar-5f7c9d8b6-x2k4q
              container: sidecar
              instance: 10.0.3.7:9464
            exp_annotations:
              description: "Prometheus could not scrape 10.0.3.7:9464 for a minute."
              runbook: "Robots on this replica are on their fail-safe. Check the pod's events and logs (OOM kill, crash loop, failed model load at start)."
              summary: "Sidecar 10.0.3.7:9464 (pod insight-sidecar-5f7c9d8b6-x2k4q) is down"
      - eval_time: 8m
        alertname: InsightSidecarDown
        exp_alerts: []

  # No sidecar target at all (every pod gone, or the ServiceMonitor not selected): only other
  # jobs' targets exist. Then replicas appear (Operator labels) and the alert clears.
  - interval: 1m
    input_series:
      - series: 'up{job="node", instance="10.0.0.9:9100"}'
        values: '1x30'
      - series: 'up{job="insight-sidecar", namespace="robots", service="insight-sidecar-metrics", endpoint="metrics", pod="insight-sidecar-5f7c9d8b6-x2k4q", container="sidecar", instance="10.0.3.7:9464"}'
        values: '_x15 1x15'
    alert_rule_test:
      - eval_time: 3m
        alertname: InsightSidecarAbsent
        exp_alerts: []
      - eval_time: 10m
        alertname: InsightSidecarAbsent
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "Prometheus scrapes no INSIGHT sidecar"
              description: "No target of job insight-sidecar (or insight-sidecar-metrics) for five minutes: no replica runs, or Prometheus does not discover them."
              runbook: "Check the Deployment's pods (kubectl get pods -l app.kubernetes.io/name=insight-sidecar) and Prometheus's targets page; under the Operator, that the Prometheus resource's serviceMonitorSelector and serviceMonitorNamespaceSelector select deploy/k8s/servicemonitor.yaml."
      - eval_time: 20m
        alertname: InsightSidecarAbsent
        exp_alerts: []

  # The compose fleet's target, scraped throughout: never absent.
  - interval: 1m
    input_series:
      - series: 'up{job="insight-sidecar", instance="sidecar:9464"}'
        values: '1x30'
    alert_rule_test:
      - eval_time: 20m
        alertname: InsightSidecarAbsent
        exp_alerts: []

  # Health NOT_SERVING for 5 minutes (no model loaded), then SERVING.
  - interval: 1m
    input_series:
      - series: 'insight_serving{job="insight-sidecar", instance="a"}'
        values: '1 1 0 0 0 0 0 1 1 1'
    alert_rule_test:
      - eval_time: 1m
        alertname: InsightSidecarNotServing
        exp_alerts: []
      - eval_time: 6m
        alertname: InsightSidecarNotServing
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-sidecar
              instance: a
            exp_annotations:
              description: "The process answers scrapes but its health is NOT_SERVING: no model is loaded or it is stuck draining."
              runbook: "Check the startup log for the model path and insight_model_reloads_total; a drain that lasts more than the grace period means a stuck request: restart the pod."
              summary: "Sidecar a is not serving"
      - eval_time: 9m
        alertname: InsightSidecarNotServing
        exp_alerts: []

  # 5% of requests refused as overloaded for 10 minutes.
  - interval: 1m
    input_series:
      - series: 'insight_steps_scored_total{transport="grpc", instance="a"}'
        values: '0+1000x40'
      - series: 'insight_requests_rejected_total{reason="overloaded", instance="a"}'
        values: '0x10 0+50x10 500x20'
    alert_rule_test:
      - eval_time: 9m
        alertname: InsightRequestsRejected
        exp_alerts: []
      - eval_time: 19m
        alertname: InsightRequestsRejected
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              description: "More than 1% of scoring requests were refused over the last 5 minutes."
              runbook: "insight_requests_rejected_total by reason: overload means scale out, invalid_argument means a client sends bad payloads (a policy or client version mismatch)."
              summary: "4.762% of sidecar requests are rejected"
      - eval_time: 35m
        alertname: InsightRequestsRejected
        exp_alerts: []

  # One failed hot reload; the alert clears 15 minutes later.
  - interval: 1m
    input_series:
      - series: 'insight_model_reloads_total{result="failure", job="insight-sidecar", instance="a"}'
        values: '0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: InsightModelReloadFailed
        exp_alerts: []
      - eval_time: 4m
        alertname: InsightModelReloadFailed
        exp_alerts:
          - exp_labels:
              severity: warning
              result: failure
              job: insight-sidecar
              instance: a
            exp_annotations:
              description: "A hot reload was refused (bad file or contract); the previous model is still serving."
              runbook: "Run `insight checkpoint info` on the new checkpoint to see which field is wrong, fix it and reload again (SIGHUP)."
              summary: "Model reload failed on a"
      - eval_time: 24m
        alertname: InsightModelReloadFailed
        exp_alerts: []

  # Half the steps carry more tokens than the model saw, from minute 10 on.
  - interval: 1m
    input_series:
      - series: 'insight_steps_scored_total{transport="grpc", instance="a"}'
        values: '0+1000x60'
      - series: 'insight_out_of_range_steps_total{reason="more_tokens", instance="a"}'
        values: '0x10 0+500x50'
    alert_rule_test:
      - eval_time: 20m
        alertname: InsightStepsOutsideModelRange
        exp_alerts: []
      - eval_time: 45m
        alertname: InsightStepsOutsideModelRange
        exp_alerts:
          - exp_labels:
              severity: warning
              instance: a
            exp_annotations:
              summary: "50% of steps on a lie outside the model's token range"
              description: "The policy sends steps with fewer or more action tokens than the serving model saw in training (its card's token_range); its help decisions on them are extrapolation."
              runbook: "insight_out_of_range_steps_total by reason and `insight checkpoint info` (provenance token_range) tell which side; serve a model trained on this policy's steps (record with --record, label, train and promote: docs/flywheel.md)."

  # The same fleet with every step inside the range: no alert.
  - interval: 1m
    input_series:
      - series: 'insight_steps_scored_total{transport="grpc", instance="a"}'
        values: '0+1000x60'
      - series: 'insight_out_of_range_steps_total{reason="more_tokens", instance="a"}'
        values: '0x60'
    alert_rule_test:
      - eval_time: 45m
        alertname: InsightStepsOutsideModelRange
        exp_alerts: []


  # From minute 10 to 40, 10 of every 110 robot decisions are client-side fail-safes.
  - interval: 1m
    input_series:
      - series: 'insight_steps_scored_total{transport="grpc", instance="a"}'
        values: '0+6000x60'
      - series: 'insight_client_fail_safes_total{reason="DEADLINE_EXCEEDED", instance="a"}'
        values: '0x10 0+600x30 18000x20'
      - series: 'insight_client_fail_safes_total{reason="UNAVAILABLE", instance="a"}'
        values: '0x60'
    alert_rule_test:
      - eval_time: 15m
        alertname: InsightClientFailSafesHigh
        exp_alerts: []
      - eval_time: 35m
        alertname: InsightClientFailSafesHigh
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              description: "Robots decided without the sidecar's answer (deadline exceeded, unavailable, overloaded) or were refused; the sidecar's own metrics do not see these steps."
              runbook: "insight_client_fail_safes_total by reason: DEADLINE_EXCEEDED means the client deadline is too tight for the latency (check score latency and the robots' network), UNAVAILABLE or RESOURCE_EXHAUSTED mean replicas are down or overloaded (scale out), a refusal code means a client sends bad requests."
              summary: "9.091% of robot decisions were client-side fail-safes"
      - eval_time: 55m
        alertname: InsightClientFailSafesHigh
        exp_alerts: []

  # The desk: a request raised at minute 0 is answered at minute 3 (the age drops to 0).
  - interval: 1m
    input_series:
      - series: 'insight_desk_oldest_open_request_age_seconds{job="insight-desk", instance="desk-a"}'
        values: '0 30 90 0 0 0'
      - series: 'insight_desk_oldest_open_request_age_seconds{job="insight-desk", instance="desk-b"}'
        values: '0 30 90 0 0 0'
    alert_rule_test:
      - eval_time: 1m
        alertname: InsightDeskRequestWaiting
        exp_alerts: []
      - eval_time: 2m
        alertname: InsightDeskRequestWaiting
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              description: "The oldest open help request on the desk is more than a minute old; its robot is stopped in its safe state until someone answers."
              runbook: "Open the desk's page and answer it (take over, resume or abort); if nobody is on shift, page the on-call operator. insight_desk_open_requests says how many wait."
              summary: "A help request has waited 1m 30s for an operator"
      - eval_time: 4m
        alertname: InsightDeskRequestWaiting
        exp_alerts: []

  # The desk is down from minute 5 to 10, then its database from minute 15 to 20.
  - interval: 1m
    input_series:
      - series: 'up{job="insight-desk", instance="desk-a"}'
        values: '1x4 0x5 1x20'
      - series: 'insight_desk_database_up{job="insight-desk", instance="desk-a"}'
        values: '1x4 _x5 1x4 0x5 1x10'
    alert_rule_test:
      - eval_time: 4m
        alertname: InsightDeskDown
        exp_alerts: []
      - eval_time: 8m
        alertname: InsightDeskDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-desk
              instance: desk-a
            exp_annotations:
              description: "Prometheus could not scrape the desk at desk-a for a minute; robots that ask for help there keep retrying and stay stopped."
              runbook: "Check the desk's process or pod logs (`insight desk serve` logs one line when it listens); its requests are in the database, so a restart loses none (docs/operations.md, \"Running the desk\")."
              summary: "Help desk desk-a is down"
      - eval_time: 12m
        alertname: InsightDeskDown
        exp_alerts: []
      - eval_time: 14m
        alertname: InsightDeskDatabaseDown
        exp_alerts: []
      - eval_time: 18m
        alertname: InsightDeskDatabaseDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: insight-desk
              instance: desk-a
            exp_annotations:
              description: "The desk answers but its database does not: it refuses new help requests (503) and /readyz fails, so robots keep retrying and stay stopped."
              runbook: "Check the database the desk's --db names (PostgreSQL up, credentials, disk; for SQLite the file and its directory); the desk reconnects by itself."
              summary: "Help desk desk-a cannot reach its database"
      - eval_time: 22m
        alertname: InsightDeskDatabaseDown
        exp_alerts: []

  # Database errors at 1/s from minute 10 to 20.
  - interval: 1m
    input_series:
      - series: 'insight_desk_errors_total{cause="database", job="insight-desk", instance="desk-a"}'
        values: '0x10 0+60x10 600x20'
      - series: 'insight_desk_errors_total{cause="bad_request", job="insight-desk", instance="desk-a"}'
        values: '0+60x40'
    alert_rule_test:
      - eval_time: 12m
        alertname: InsightDeskErrors
        exp_alerts: []
      - eval_time: 19m
        alertname: InsightDeskErrors
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              description: "The desk answered database, internal or overloaded errors for five minutes; robots retry, but requests and answers are delayed."
              runbook: "insight_desk_errors_total by cause: database points at the database (see InsightDeskDatabaseDown), overloaded at more concurrent long polls than --max-waiters (raise it or add replicas), internal at a bug (the desk logs each with a traceback)."
              summary: "The help desk failed 1 requests/s over 5 minutes"
      - eval_time: 30m
        alertname: InsightDeskErrors
        exp_alerts: []
