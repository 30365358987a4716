# Unit tests of den3d-rules.yml: promtool test rules den3d-rules.test.yml
rule_files:
- den3d-rules.yml
evaluation_interval: 1m
tests:
- name: a replica that stops answering its scrape
  interval: 1m
  input_series:
  - series: up{job="den3d",instance="api-1"}
    values: 1 1 0 0 0 0
  - series: up{job="den3d",instance="api-2"}
    values: 1 1 1 1 1 1
  alert_rule_test:
  - eval_time: 1m
    alertname: Den3dApiDown
    exp_alerts: []
  - eval_time: 5m
    alertname: Den3dApiDown
    exp_alerts:
    - exp_labels:
        severity: critical
        job: den3d
        instance: api-1
      exp_annotations:
        summary: A den3d API replica does not answer its /metrics scrape
        runbook: docs/deployment.md#alerts
- name: no learning worker alive, seen by both replicas
  interval: 1m
  input_series:
  - series: den3d_learning_workers_alive{job="den3d",instance="api-1"}
    values: 1 1 0x10
  - series: den3d_learning_workers_alive{job="den3d",instance="api-2"}
    values: 1 1 0x10
  - series: den3d_worker_supervisor_given_up{job="den3d",instance="api-1"}
    values: 0 0 0 1 1 1
  alert_rule_test:
  - eval_time: 4m
    alertname: Den3dNoLearningWorker
    exp_alerts: []
  - eval_time: 10m
    alertname: Den3dNoLearningWorker
    exp_alerts:
    - exp_labels:
        severity: critical
      exp_annotations:
        summary: 'No learning worker has a recent heartbeat: nothing taught is being learned'
        runbook: docs/deployment.md#alerts
  - eval_time: 2m
    alertname: Den3dWorkerSupervisorGaveUp
    exp_alerts: []
  - eval_time: 4m
    alertname: Den3dWorkerSupervisorGaveUp
    exp_alerts:
    - exp_labels:
        severity: critical
      exp_annotations:
        summary: den3d serve stopped restarting its crashing learning worker
        runbook: docs/deployment.md#alerts
- name: queued jobs ageing
  interval: 1m
  input_series:
  - series: den3d_learning_oldest_queued_job_age_seconds{job="den3d",instance="api-1"}
    values: 0+60x30
  alert_rule_test:
  - eval_time: 10m
    alertname: Den3dQueuedJobsAgeing
    exp_alerts: []
  - eval_time: 25m
    alertname: Den3dQueuedJobsAgeing
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: A learning job has waited in the queue for over 15 minutes
        runbook: docs/deployment.md#alerts
- name: a learning job fails
  interval: 1m
  input_series:
  - series: den3d_learning_jobs{job="den3d",instance="api-1",status="failed"}
    values: 0x40 1x40
  - series: den3d_learning_jobs{job="den3d",instance="api-1",status="succeeded"}
    values: 0+1x80
  alert_rule_test:
  - eval_time: 20m
    alertname: Den3dLearningJobsFailing
    exp_alerts: []
  - eval_time: 50m
    alertname: Den3dLearningJobsFailing
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: Learning jobs failed in the last 30 minutes (den3d jobs list)
        runbook: docs/deployment.md#alerts
  - eval_time: 80m
    alertname: Den3dLearningJobsFailing
    exp_alerts: []
- name: a version held back by the auto policy
  interval: 1m
  input_series:
  - series: den3d_model_versions{job="den3d",instance="api-1",decision="promoted"}
    values: 2x20
  - series: den3d_model_versions{job="den3d",instance="api-2",decision="promoted"}
    values: 2x20
  - series: den3d_model_versions{job="den3d",instance="api-1",decision="held"}
    values: 0x5 1x15
  alert_rule_test:
  - eval_time: 5m
    alertname: Den3dVersionAwaitsReview
    exp_alerts: []
  - eval_time: 15m
    alertname: Den3dVersionAwaitsReview
    exp_alerts:
    - exp_labels:
        severity: info
        decision: held
      exp_annotations:
        summary: 'A learned model version waits for an admin: den3d models show / activate / discard'
        runbook: docs/deployment.md#alerts
- name: recognize server errors, not 503s
  interval: 1m
  input_series:
  - series: den3d_http_requests_total{job="den3d",instance="api-1",route="/v1/recognize",method="POST",status="200"}
    values: 0+600x20
  - series: den3d_http_requests_total{job="den3d",instance="api-1",route="/v1/recognize",method="POST",status="500"}
    values: 0+60x20
  alert_rule_test:
  - eval_time: 3m
    alertname: Den3dRecognizeErrors
    exp_alerts: []
  - eval_time: 10m
    alertname: Den3dRecognizeErrors
    exp_alerts:
    - exp_labels:
        severity: critical
      exp_annotations:
        summary: More than 1% of recognize requests fail with a server error
        runbook: docs/deployment.md#alerts
  - eval_time: 15m
    alertname: Den3dLoadShedding
    exp_alerts: []
- name: load shedding answers 503, which is not a recognize error
  interval: 1m
  input_series:
  - series: den3d_http_requests_total{job="den3d",instance="api-1",route="/v1/recognize",method="POST",status="200"}
    values: 0+600x30
  - series: den3d_http_requests_total{job="den3d",instance="api-1",route="/v1/recognize",method="POST",status="503"}
    values: 0+120x30
  - series: den3d_recognize_refused_total{job="den3d",instance="api-1"}
    values: 0+120x30
  alert_rule_test:
  - eval_time: 5m
    alertname: Den3dLoadShedding
    exp_alerts: []
  - eval_time: 15m
    alertname: Den3dLoadShedding
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: More than 5% of recognize requests are shed (503, DEN3D_RECOGNIZE_MAX_IN_FLIGHT)
        runbook: docs/deployment.md#alerts
  - eval_time: 15m
    alertname: Den3dRecognizeErrors
    exp_alerts: []
- name: recognize p99 above 500 ms
  interval: 1m
  input_series:
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="0.1"}
    values: 0+600x30
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="0.5"}
    values: 0+600x30
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="1.0"}
    values: 0+1000x30
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="+Inf"}
    values: 0+1000x30
  alert_rule_test:
  - eval_time: 5m
    alertname: Den3dRecognizeLatencyP99High
    exp_alerts: []
  - eval_time: 15m
    alertname: Den3dRecognizeLatencyP99High
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: Recognize p99 latency is above 500 ms
        runbook: docs/deployment.md#alerts
- name: recognize p99 well under 500 ms
  interval: 1m
  input_series:
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="0.1"}
    values: 0+1000x30
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="0.5"}
    values: 0+1000x30
  - series: den3d_http_request_seconds_bucket{job="den3d",instance="api-1",route="/v1/recognize",method="POST",le="+Inf"}
    values: 0+1000x30
  alert_rule_test:
  - eval_time: 25m
    alertname: Den3dRecognizeLatencyP99High
    exp_alerts: []
- name: recognitions not kept, database unreadable
  interval: 1m
  input_series:
  - series: den3d_recognitions_not_stored_total{job="den3d",instance="api-1"}
    values: 0x5 0+60x25
  - series: den3d_learning_stats_age_seconds{job="den3d",instance="api-1"}
    values: 5x5 60+60x20
  alert_rule_test:
  - eval_time: 5m
    alertname: Den3dRecognitionsNotStored
    exp_alerts: []
  - eval_time: 25m
    alertname: Den3dRecognitionsNotStored
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: Recognitions are not being kept for correct (write-behind full or database failing)
        runbook: docs/deployment.md#alerts
  - eval_time: 5m
    alertname: Den3dDatabaseUnreadable
    exp_alerts: []
  - eval_time: 15m
    alertname: Den3dDatabaseUnreadable
    exp_alerts:
    - exp_labels:
        severity: critical
      exp_annotations:
        summary: The learning numbers have not been read from the database for over 2 minutes
        runbook: docs/deployment.md#alerts
- name: the unknown share jumps from 10% to 50%
  interval: 1m
  input_series:
  - series: den3d_recognitions_total{job="den3d",instance="api-1",known="false"}
    values: 0+6x400 2430+30x100
  - series: den3d_recognitions_total{job="den3d",instance="api-1",known="true"}
    values: 0+54x400 21630+30x100
  alert_rule_test:
  - eval_time: 390m
    alertname: Den3dUnknownRateJump
    exp_alerts: []
  - eval_time: 480m
    alertname: Den3dUnknownRateJump
    exp_alerts:
    - exp_labels:
        severity: warning
      exp_annotations:
        summary: The share of unknown answers jumped (over twice the previous six hours, over 20%)
        runbook: docs/deployment.md#alerts
