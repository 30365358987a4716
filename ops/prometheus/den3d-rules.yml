# Alert rules for a den3d fleet, on the metrics its API replicas export at /metrics
# (service/observability/metrics.py, service/learning/learning_monitor.py). Scrape every replica with job="den3d".
# The learning-side series (workers, jobs, versions) are read from the shared database, so
# every replica reports the same values: they are aggregated with max, never sum.
# Checked by `promtool check rules`, unit-tested by den3d-rules.test.yml (`promtool test rules`).
groups:
  - name: den3d-availability
    rules:
      - alert: Den3dApiDown
        expr: up{job="den3d"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "A den3d API replica does not answer its /metrics scrape"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dRecognizeErrors
        # 5xx other than 503 (503 is load shedding or a stale-database refusal, alerted below).
        expr: |
          sum(rate(den3d_http_requests_total{route=~"/v1/recognize.*",status=~"5..",status!="503"}[5m]))
            / sum(rate(den3d_http_requests_total{route=~"/v1/recognize.*"}[5m])) > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "More than 1% of recognize requests fail with a server error"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dLoadShedding
        expr: |
          sum(rate(den3d_recognize_refused_total[5m]))
            / sum(rate(den3d_http_requests_total{route=~"/v1/recognize.*"}[5m])) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "More than 5% of recognize requests are shed (503, DEN3D_RECOGNIZE_MAX_IN_FLIGHT)"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dRecognizeLatencyP99High
        expr: |
          histogram_quantile(0.99,
            sum by (le) (rate(den3d_http_request_seconds_bucket{route=~"/v1/recognize.*",method="POST"}[5m]))
          ) > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Recognize p99 latency is above 500 ms"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dRecognitionsNotStored
        expr: sum(rate(den3d_recognitions_not_stored_total[5m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Recognitions are not being kept for correct (write-behind full or database failing)"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dDatabaseUnreadable
        expr: max(den3d_learning_stats_age_seconds) > 120
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "The learning numbers have not been read from the database for over 2 minutes"
          runbook: "docs/deployment.md#alerts"

  - name: den3d-learning
    rules:
      - alert: Den3dNoLearningWorker
        expr: max(den3d_learning_workers_alive) < 1
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No learning worker has a recent heartbeat: nothing taught is being learned"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dWorkerSupervisorGaveUp
        expr: max(den3d_worker_supervisor_given_up) == 1
        labels:
          severity: critical
        annotations:
          summary: "den3d serve stopped restarting its crashing learning worker"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dQueuedJobsAgeing
        expr: max(den3d_learning_oldest_queued_job_age_seconds) > 900
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "A learning job has waited in the queue for over 15 minutes"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dLearningJobsFailing
        # den3d_learning_jobs is a count of the jobs table's rows by status: a rise of the
        # failed count over 30 minutes is a new failure.
        expr: |
          max(den3d_learning_jobs{status="failed"})
            - (max(den3d_learning_jobs{status="failed"} offset 30m) or vector(0)) > 0
        labels:
          severity: warning
        annotations:
          summary: "Learning jobs failed in the last 30 minutes (den3d jobs list)"
          runbook: "docs/deployment.md#alerts"

      - alert: Den3dVersionAwaitsReview
        # held: the auto policy kept a version back (old categories lost held-out accuracy);
        # candidate: the manual policy waits for an admin. Either way an admin decides.
        expr: max by (decision) (den3d_model_versions{decision=~"held|candidate"}) > 0
        for: 5m
        labels:
          severity: info
        annotations:
          summary: "A learned model version waits for an admin: den3d models show / activate / discard"
          runbook: "docs/deployment.md#alerts"

  - name: den3d-recognition-quality
    rules:
      - alert: Den3dUnknownRateJump
        # The share of "I don't know" answers over 30 minutes is over twice that of the six
        # hours before, and over 20%: new objects, a moved camera, or a broken model.
        expr: |
          (
            sum(rate(den3d_recognitions_total{known="false"}[30m]))
              / sum(rate(den3d_recognitions_total[30m]))
          ) > 2 * (
            sum(rate(den3d_recognitions_total{known="false"}[6h] offset 30m))
              / sum(rate(den3d_recognitions_total[6h] offset 30m))
          )
          and
          (
            sum(rate(den3d_recognitions_total{known="false"}[30m]))
              / sum(rate(den3d_recognitions_total[30m]))
          ) > 0.2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "The share of unknown answers jumped (over twice the previous six hours, over 20%)"
          runbook: "docs/deployment.md#alerts"
