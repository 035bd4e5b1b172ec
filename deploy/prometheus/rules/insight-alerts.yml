# Alerts for the INSIGHT sidecar fleet. Every alert has a summary, a description and a runbook
# line; deploy/prometheus/tests/alerts_test.yml fires and clears each one (promtool test rules).
groups:
  - name: insight-alerts
    interval: 5s
    rules:
      - alert: InsightHelpTriggerRateSpike
        # The last 5 minutes ask for help at more than 3x the rate of the previous 6 hours (and
        # at least 5% of steps): a policy update, a new site or a sensor fault.
        expr: >-
          insight:help_trigger_ratio:rate5m > 0.05
          and insight:help_trigger_ratio:rate5m
            > 3 * avg_over_time(insight:help_trigger_ratio:rate5m[6h] offset 10m)
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Help-trigger rate {{ $value | humanizePercentage }} is far above its 6h baseline"
          description: >-
            The fleet asks for help on {{ $value | humanizePercentage }} of steps over the last
            5 minutes, more than three times its average of the previous six hours.
          runbook: >-
            Check insight_help_triggers_total by reason: decode_failure points at the policy
            server, model at the scene or policy version, fail_safe at the sidecar itself; compare
            with the last deploy of the policy and of the sidecar's model (insight_model_info).
      - alert: InsightScoreLatencyHigh
        # The latency objective: p99 of request-to-reply time stays below 5 ms.
        expr: insight:score_duration_seconds:p99_5m > 0.005
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Sidecar p99 score latency {{ $value | humanizeDuration }} breaches the 5 ms objective"
          description: >-
            The 99th percentile of insight_score_duration_seconds over 5 minutes is above 5 ms;
            robots with tight deadlines fall back to their fail-safe.
          runbook: >-
            Look at insight_queue_depth and insight_batch_size: a full queue means add replicas
            (the HPA) or robots; a large model time (insight_model_duration_seconds) means CPU
            throttling or a bigger model.
      - alert: InsightSidecarDown
        # The job is insight-sidecar in the compose and local scrape configs (job_name) and under
        # the Prometheus Operator (the ServiceMonitor's jobLabel takes the metrics Service's
        # app.kubernetes.io/name); a ServiceMonitor without jobLabel names the job after the
        # Service, insight-sidecar-metrics. Both are matched; tests/alerts_test.yml has both label sets.
        expr: up{job=~"insight-sidecar|insight-sidecar-metrics"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Sidecar {{ $labels.instance }}{{ with $labels.pod }} (pod {{ . }}){{ end }} is down"
          description: "Prometheus could not scrape {{ $labels.instance }} for a minute."
          runbook: >-
            Robots on this replica are on their fail-safe. Check the pod's events and logs
            (OOM kill, crash loop, failed model load at start).
      - alert: InsightSidecarAbsent
        # No sidecar target at all: InsightSidecarDown cannot fire without an `up` series. Under
        # the Operator: every pod gone (deleted, unschedulable) or the ServiceMonitor not picked
        # up by the Prometheus resource's serviceMonitorSelector; elsewhere: a scrape config
        # whose job is named otherwise.
        expr: absent(up{job=~"insight-sidecar|insight-sidecar-metrics"})
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "Prometheus scrapes no INSIGHT sidecar"
          description: >-
            No target of job insight-sidecar (or insight-sidecar-metrics) for five minutes: no
            replica runs, or Prometheus does not discover them.
          runbook: >-
            Check the Deployment's pods (kubectl get pods -l app.kubernetes.io/name=insight-sidecar)
            and Prometheus's targets page; under the Operator, that the Prometheus resource's
            serviceMonitorSelector and serviceMonitorNamespaceSelector select deploy/k8s/servicemonitor.yaml.
      - alert: InsightSidecarNotServing
        # Up, but its gRPC health service does not report SERVING (no model, or draining).
        expr: insight_serving == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "Sidecar {{ $labels.instance }} is not serving"
          description: >-
            The process answers scrapes but its health is NOT_SERVING: no model is loaded or it
            is stuck draining.
          runbook: >-
            Check the startup log for the model path and insight_model_reloads_total; a drain
            that lasts more than the grace period means a stuck request: restart the pod.
      - alert: InsightRequestsRejected
        expr: insight:requests_rejected_ratio:rate5m > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of sidecar requests are rejected"
          description: "More than 1% of scoring requests were refused over the last 5 minutes."
          runbook: >-
            insight_requests_rejected_total by reason: overload means scale out, invalid_argument
            means a client sends bad payloads (a policy or client version mismatch).
      - alert: InsightModelReloadFailed
        expr: increase(insight_model_reloads_total{result="failure"}[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "Model reload failed on {{ $labels.instance }}"
          description: >-
            A hot reload was refused (bad file or contract); the previous model is still serving.
          runbook: >-
            Run `insight checkpoint info` on the new checkpoint to see which field is wrong, fix
            it and reload again (SIGHUP).
      - alert: InsightStepsOutsideModelRange
        # More than 10% of scored steps carry fewer or more tokens than the model was trained on.
        expr: >-
          sum by (instance) (rate(insight_out_of_range_steps_total[15m]))
            / sum by (instance) (rate(insight_steps_scored_total[15m])) > 0.1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of steps on {{ $labels.instance }} lie outside the model's token range"
          description: >-
            The policy sends steps with fewer or more action tokens than the serving model saw in
            training (its card's token_range); its help decisions on them are extrapolation.
          runbook: >-
            insight_out_of_range_steps_total by reason and `insight checkpoint info` (provenance
            token_range) tell which side; serve a model trained on this policy's steps (record
            with --record, label, train and promote: docs/flywheel.md).
      - alert: InsightClientFailSafesHigh
        # More than 2% of the fleet's step decisions over 10 minutes were the robots' own
        # fail-safes or refusals (reported with each robot's next accepted step), for 10 minutes.
        expr: >-
          sum(rate(insight_client_fail_safes_total[10m]))
            / (sum(rate(insight_steps_scored_total[10m])) + sum(rate(insight_client_fail_safes_total[10m])))
            > 0.02
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value | humanizePercentage }} of robot decisions were client-side fail-safes"
          description: >-
            Robots decided without the sidecar's answer (deadline exceeded, unavailable,
            overloaded) or were refused; the sidecar's own metrics do not see these steps.
          runbook: >-
            insight_client_fail_safes_total by reason: DEADLINE_EXCEEDED means the client deadline
            is too tight for the latency (check score latency and the robots' network),
            UNAVAILABLE or RESOURCE_EXHAUSTED mean replicas are down or overloaded (scale out), a
            refusal code means a client sends bad requests.
  # The help desk (`insight desk`, docs/desk.md): a robot that asked for help is stopped until a
  # person answers. Its job is insight-desk (scrape the desk's /metrics, port 8470 by default).
  - name: insight-desk-alerts
    interval: 5s
    rules:
      - alert: InsightDeskRequestWaiting
        # The queue gauge is read from the desk's database at scrape, the same on every replica:
        # max() over replicas is the oldest open request.
        expr: max(insight_desk_oldest_open_request_age_seconds) > 60
        labels:
          severity: critical
        annotations:
          summary: "A help request has waited {{ $value | humanizeDuration }} for an operator"
          description: >-
            The oldest open help request on the desk is more than a minute old; its robot is
            stopped in its safe state until someone answers.
          runbook: >-
            Open the desk's page and answer it (take over, resume or abort); if nobody is on
            shift, page the on-call operator. insight_desk_open_requests says how many wait.
      - alert: InsightDeskDown
        expr: up{job="insight-desk"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Help desk {{ $labels.instance }} is down"
          description: >-
            Prometheus could not scrape the desk at {{ $labels.instance }} for a minute; robots
            that ask for help there keep retrying and stay stopped.
          runbook: >-
            Check the desk's process or pod logs (`insight desk serve` logs one line when it
            listens); its requests are in the database, so a restart loses none (docs/operations.md,
            "Running the desk").
      - alert: InsightDeskDatabaseDown
        expr: insight_desk_database_up == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "Help desk {{ $labels.instance }} cannot reach its database"
          description: >-
            The desk answers but its database does not: it refuses new help requests (503) and
            /readyz fails, so robots keep retrying and stay stopped.
          runbook: >-
            Check the database the desk's --db names (PostgreSQL up, credentials, disk; for
            SQLite the file and its directory); the desk reconnects by itself.
      - alert: InsightDeskErrors
        # Server-side failures: database errors, internal errors and refused long polls (too many
        # waiters). Client mistakes (bad_request, unauthorized, ...) are in the same counter.
        expr: sum(rate(insight_desk_errors_total{cause=~"database|internal|overloaded"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "The help desk failed {{ $value | humanize }} requests/s over 5 minutes"
          description: >-
            The desk answered database, internal or overloaded errors for five minutes; robots
            retry, but requests and answers are delayed.
          runbook: >-
            insight_desk_errors_total by cause: database points at the database (see
            InsightDeskDatabaseDown), overloaded at more concurrent long polls than --max-waiters
            (raise it or add replicas), internal at a bug (the desk logs each with a traceback).
