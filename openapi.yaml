components:
  schemas:
    BatchItemIn:
      additionalProperties: false
      description: 'One object of a frame: three base64 views, or a segmented point cloud.'
      properties:
        points:
          anyOf:
          - items:
              items:
                type: number
              maxItems: 3
              minItems: 3
              type: array
            type: array
          - type: 'null'
          default: null
          description: '[[x, y, z], ...]'
          title: Points
        views:
          anyOf:
          - items:
              type: string
            type: array
          - type: 'null'
          default: null
          description: 'base64 PNG/JPEG: view_0, view_1, view_2 (exactly 3)'
          title: Views
      title: BatchItemIn
      type: object
    BatchItemOut:
      description: Exactly one of ``result`` and ``error``.
      properties:
        error:
          anyOf:
          - $ref: '#/components/schemas/Problem'
          - type: 'null'
          description: why this item was not recognized
        result:
          anyOf:
          - $ref: '#/components/schemas/Recognition'
          - type: 'null'
      title: BatchItemOut
      type: object
    Category:
      properties:
        created_at:
          format: date-time
          title: Created At
          type: string
        example_count:
          title: Example Count
          type: integer
        first_taught_at:
          anyOf:
          - format: date-time
            type: string
          - type: 'null'
          title: First Taught At
        name:
          title: Name
          type: string
        note:
          anyOf:
          - type: string
          - type: 'null'
          description: what a not_learned category's admin can do
          title: Note
        output_index:
          anyOf:
          - type: integer
          - type: 'null'
          description: output unit in the active head
          title: Output Index
        state:
          anyOf:
          - enum:
            - learned
            - pending
            - not_learned
            type: string
          - type: 'null'
          description: 'learned, pending or not_learned (null: no training example)'
          title: State
      required:
      - name
      - example_count
      - first_taught_at
      - created_at
      title: Category
      type: object
    CategoryList:
      properties:
        categories:
          items:
            $ref: '#/components/schemas/Category'
          title: Categories
          type: array
      required:
      - categories
      title: CategoryList
      type: object
    CategoryScore:
      properties:
        accuracy:
          title: Accuracy
          type: number
        n:
          description: held-out rows of this category
          title: N
          type: integer
      required:
      - n
      - accuracy
      title: CategoryScore
      type: object
    Change:
      description: 'A change to what den3d knows, asked for by someone: it makes a new version.'
      properties:
        applied_version:
          anyOf:
          - type: integer
          - type: 'null'
          description: the first version that applies it
          title: Applied Version
        category:
          description: the category it acts on (its name at the time)
          title: Category
          type: string
        created_at:
          format: date-time
          title: Created At
          type: string
        example_ids:
          description: forget_examples only
          items:
            type: string
          title: Example Ids
          type: array
        examples_affected:
          title: Examples Affected
          type: integer
        id:
          title: Id
          type: integer
        job_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Job Id
        kind:
          enum:
          - forget_category
          - rename
          - merge
          - forget_examples
          title: Kind
          type: string
        purge:
          default: false
          description: examples deleted outright, not tombstoned
          title: Purge
          type: boolean
        requested_by:
          title: Requested By
          type: string
        target:
          anyOf:
          - type: string
          - type: 'null'
          description: the new name (rename) or the merge target
          title: Target
      required:
      - id
      - kind
      - category
      - examples_affected
      - requested_by
      - created_at
      - job_id
      title: Change
      type: object
    ChangeAccepted:
      properties:
        change:
          $ref: '#/components/schemas/Change'
        job:
          anyOf:
          - $ref: '#/components/schemas/Job'
          - type: 'null'
          description: the finished job, with ?wait=true
        replayed:
          default: false
          description: 'the change had already been made: nothing new'
          title: Replayed
          type: boolean
      required:
      - change
      title: ChangeAccepted
      type: object
    ChangeList:
      properties:
        changes:
          items:
            $ref: '#/components/schemas/Change'
          title: Changes
          type: array
      required:
      - changes
      title: ChangeList
      type: object
    CorrectIn:
      additionalProperties: false
      description: Either a ``recognition_id`` the service kept, or the views themselves, plus the label.
      properties:
        label:
          maxLength: 64
          minLength: 1
          title: Label
          type: string
        recognition_id:
          anyOf:
          - maxLength: 64
            minLength: 1
            pattern: ^[A-Za-z0-9-]{1,64}$
            type: string
          - type: 'null'
          default: null
          description: from /v1/recognize
          title: Recognition Id
        views:
          anyOf:
          - items:
              type: string
            type: array
          - type: 'null'
          default: null
          title: Views
      required:
      - label
      title: CorrectIn
      type: object
    Evaluation:
      description: A candidate scored against the active version on held-out rows no version trains on.
      properties:
        active:
          anyOf:
          - $ref: '#/components/schemas/HeadScore'
          - type: 'null'
          description: null for the first version
        candidate:
          $ref: '#/components/schemas/HeadScore'
        categories_without_held_out:
          description: 'too few examples to hold any out: not gated, taught more to be'
          items:
            type: string
          title: Categories Without Held Out
          type: array
        confusions:
          description: 'new categories whose held-out rows the candidate mostly answers as one old category:
            {category, answered_as, rows, of} (one object under two names?)'
          items:
            additionalProperties: true
            type: object
          title: Confusions
          type: array
        held_out_rows:
          title: Held Out Rows
          type: integer
        look_alikes:
          description: 'categories whose new examples the active version, before learning them, answered
            as one other category, known and confidently: {category, looks_like, rows, known, of, new,
            held} (held: more than DEN3D_PROMOTION_LOOKALIKE_SHARE of them)'
          items:
            additionalProperties: true
            type: object
          title: Look Alikes
          type: array
        lost_rows:
          anyOf:
          - type: integer
          - type: 'null'
          description: old-category rows the active version got right and the candidate gets wrong, net
            of the reverse
          title: Lost Rows
        max_old_drop_points:
          title: Max Old Drop Points
          type: number
        old_drop_points:
          anyOf:
          - type: number
          - type: 'null'
          description: active minus candidate old-category accuracy, in points
          title: Old Drop Points
        policy:
          enum:
          - auto
          - manual
          title: Policy
          type: string
      required:
      - held_out_rows
      - candidate
      - policy
      - max_old_drop_points
      title: Evaluation
      type: object
    ExampleList:
      properties:
        category:
          title: Category
          type: string
        examples:
          items:
            $ref: '#/components/schemas/StoredExample'
          title: Examples
          type: array
        total:
          title: Total
          type: integer
      required:
      - category
      - total
      - examples
      title: ExampleList
      type: object
    HeadScore:
      description: One head's top-1 accuracy on the held-out rows.
      properties:
        accuracy:
          anyOf:
          - type: number
          - type: 'null'
          description: all held-out rows; null when there are none
          title: Accuracy
        old_accuracy:
          anyOf:
          - type: number
          - type: 'null'
          description: held-out rows of the categories the active version knew
          title: Old Accuracy
        per_category:
          additionalProperties:
            $ref: '#/components/schemas/CategoryScore'
          title: Per Category
          type: object
        version:
          anyOf:
          - type: integer
          - type: 'null'
          description: 'null: the candidate itself, not yet stored'
          title: Version
      title: HeadScore
      type: object
    Health:
      properties:
        status:
          title: Status
          type: string
      required:
      - status
      title: Health
      type: object
    Job:
      properties:
        attempts:
          title: Attempts
          type: integer
        base_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Base Version
        created_at:
          format: date-time
          title: Created At
          type: string
        error:
          anyOf:
          - type: string
          - type: 'null'
          title: Error
        finished_at:
          anyOf:
          - format: date-time
            type: string
          - type: 'null'
          title: Finished At
        id:
          title: Id
          type: string
        kind:
          title: Kind
          type: string
        message:
          anyOf:
          - type: string
          - type: 'null'
          title: Message
        outcome:
          anyOf:
          - enum:
            - learned
            - waiting_for_second_category
            - nothing_to_learn
            type: string
          - type: 'null'
          description: 'set when a learn job succeeded: learned (result_version is the new model), waiting_for_second_category
            (stored, nothing learned yet: a model needs two categories), nothing_to_learn (an earlier
            job learned its examples; result_version is the version that did)'
          title: Outcome
        report:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Report
        result_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Result Version
        started_at:
          anyOf:
          - format: date-time
            type: string
          - type: 'null'
          title: Started At
        status:
          enum:
          - queued
          - running
          - succeeded
          - failed
          title: Status
          type: string
      required:
      - id
      - kind
      - status
      - base_version
      - result_version
      - attempts
      - error
      - message
      - report
      - created_at
      - started_at
      - finished_at
      title: Job
      type: object
    JobList:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/Job'
          title: Jobs
          type: array
      required:
      - jobs
      title: JobList
      type: object
    LearnAccepted:
      description: A category's stored examples were queued to be learned into the next version.
      properties:
        category:
          title: Category
          type: string
        examples_queued:
          description: training examples the next version learns
          title: Examples Queued
          type: integer
        job:
          anyOf:
          - $ref: '#/components/schemas/Job'
          - type: 'null'
          description: the finished job, with ?wait=true
        job_id:
          title: Job Id
          type: string
      required:
      - category
      - examples_queued
      - job_id
      title: LearnAccepted
      type: object
    Learning:
      description: The learning side of readiness; it never makes ``/readyz`` fail (recognize still works).
      properties:
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
        jobs_queued:
          anyOf:
          - type: integer
          - type: 'null'
          title: Jobs Queued
        oldest_queued_job_age_s:
          anyOf:
          - type: number
          - type: 'null'
          description: null when none waits
          title: Oldest Queued Job Age S
        read_age_s:
          anyOf:
          - type: number
          - type: 'null'
          description: age of these numbers (one background read every learning_refresh_s)
          title: Read Age S
        status:
          description: 'degraded: no learning worker alive (teaches queue, nothing is learned) or den3d
            serve gave up restarting its worker; unknown: not read from the database yet'
          enum:
          - ok
          - degraded
          - unknown
          title: Status
          type: string
        supervisor:
          anyOf:
          - enum:
            - running
            - restarting
            - given_up
            - stopped
            type: string
          - type: 'null'
          description: this process's supervised worker (den3d serve); null in a fleet API
          title: Supervisor
        worker_restarts:
          anyOf:
          - type: integer
          - type: 'null'
          title: Worker Restarts
        workers_alive:
          anyOf:
          - type: integer
          - type: 'null'
          description: workers with a recent heartbeat
          title: Workers Alive
        workers_busy:
          anyOf:
          - type: integer
          - type: 'null'
          title: Workers Busy
      required:
      - status
      title: Learning
      type: object
    ModelList:
      properties:
        active_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Active Version
        versions:
          items:
            $ref: '#/components/schemas/ModelVersion'
          title: Versions
          type: array
      required:
      - active_version
      - versions
      title: ModelList
      type: object
    ModelVersion:
      properties:
        backbone_identity:
          title: Backbone Identity
          type: string
        categories:
          items:
            type: string
          title: Categories
          type: array
        created_at:
          format: date-time
          title: Created At
          type: string
        decision:
          anyOf:
          - enum:
            - promoted
            - held
            - candidate
            - discarded
            type: string
          - type: 'null'
          description: promoted, held, candidate or discarded; null for versions before 0004
          title: Decision
        decision_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Decision Reason
        head_sha256:
          title: Head Sha256
          type: string
        hidden_sizes:
          items:
            type: integer
          title: Hidden Sizes
          type: array
        job_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Job Id
        params:
          title: Params
          type: integer
        parent_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Parent Version
        pinned:
          default: false
          description: 'an admin pinned it: the retention policy never removes its weights'
          title: Pinned
          type: boolean
        pruned_at:
          anyOf:
          - format: date-time
            type: string
          - type: 'null'
          description: 'when the retention policy (DEN3D_VERSION_KEEP_WEIGHTS) removed its weights; its
            record stays, but it can no longer be activated. Null: its weights are kept'
          title: Pruned At
        validation_accuracy:
          anyOf:
          - type: number
          - type: 'null'
          title: Validation Accuracy
        version:
          title: Version
          type: integer
      required:
      - version
      - parent_version
      - categories
      - hidden_sizes
      - params
      - validation_accuracy
      - backbone_identity
      - head_sha256
      - job_id
      - created_at
      title: ModelVersion
      type: object
    ModelVersionDetail:
      properties:
        active:
          title: Active
          type: boolean
        backbone_identity:
          title: Backbone Identity
          type: string
        categories:
          items:
            type: string
          title: Categories
          type: array
        changes:
          description: the changes it applies
          items:
            $ref: '#/components/schemas/Change'
          title: Changes
          type: array
        created_at:
          format: date-time
          title: Created At
          type: string
        decision:
          anyOf:
          - enum:
            - promoted
            - held
            - candidate
            - discarded
            type: string
          - type: 'null'
          description: promoted, held, candidate or discarded; null for versions before 0004
          title: Decision
        decision_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Decision Reason
        evaluation:
          anyOf:
          - $ref: '#/components/schemas/Evaluation'
          - type: 'null'
          description: held-out scores against the version active when it was learned
        head_sha256:
          title: Head Sha256
          type: string
        hidden_sizes:
          items:
            type: integer
          title: Hidden Sizes
          type: array
        job_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Job Id
        learned_by:
          anyOf:
          - type: string
          - type: 'null'
          description: who asked for what it learned
          title: Learned By
        novelty:
          anyOf:
          - $ref: '#/components/schemas/NoveltySummary'
          - type: 'null'
          description: null for versions learned before novelty models existed
        params:
          title: Params
          type: integer
        parent_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Parent Version
        pinned:
          default: false
          description: 'an admin pinned it: the retention policy never removes its weights'
          title: Pinned
          type: boolean
        pruned_at:
          anyOf:
          - format: date-time
            type: string
          - type: 'null'
          description: 'when the retention policy (DEN3D_VERSION_KEEP_WEIGHTS) removed its weights; its
            record stays, but it can no longer be activated. Null: its weights are kept'
          title: Pruned At
        report:
          anyOf:
          - additionalProperties: true
            type: object
          - type: 'null'
          title: Report
        shadow:
          anyOf:
          - $ref: '#/components/schemas/ShadowScore'
          - type: 'null'
        validation_accuracy:
          anyOf:
          - type: number
          - type: 'null'
          title: Validation Accuracy
        version:
          title: Version
          type: integer
      required:
      - version
      - parent_version
      - categories
      - hidden_sizes
      - params
      - validation_accuracy
      - backbone_identity
      - head_sha256
      - job_id
      - created_at
      - active
      - report
      title: ModelVersionDetail
      type: object
    NoveltySummary:
      description: How a version says "I don't know" (models/novelty.py).
      properties:
        achieved_false_unknown_rate:
          anyOf:
          - type: number
          - type: 'null'
          description: on the held-out calibration scores; null when uncalibrated
          title: Achieved False Unknown Rate
        banked_examples:
          title: Banked Examples
          type: integer
        calibrated:
          description: 'false: too few examples, a fallback threshold'
          title: Calibrated
          type: boolean
        calibration_rows:
          title: Calibration Rows
          type: integer
        calibration_rule:
          default: split
          description: 'how banked examples were held out: split (each category split in two by similarity:
            new viewpoints) or leave-one-out (new instances); DEN3D_NOVELTY_CALIBRATION'
          enum:
          - split
          - leave-one-out
          title: Calibration Rule
          type: string
        kind:
          title: Kind
          type: string
        target_false_unknown_rate:
          title: Target False Unknown Rate
          type: number
        threshold:
          title: Threshold
          type: number
      required:
      - kind
      - threshold
      - target_false_unknown_rate
      - calibration_rows
      - calibrated
      - banked_examples
      title: NoveltySummary
      type: object
    Problem:
      description: RFC 9457 problem details; every error response has this shape.
      properties:
        detail:
          title: Detail
          type: string
        errors:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            type: array
          - type: 'null'
          title: Errors
        instance:
          anyOf:
          - type: string
          - type: 'null'
          title: Instance
        status:
          title: Status
          type: integer
        title:
          title: Title
          type: string
        type:
          default: about:blank
          title: Type
          type: string
      required:
      - title
      - status
      - detail
      title: Problem
      type: object
    Ready:
      properties:
        active_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Active Version
        backbone:
          title: Backbone
          type: string
        database:
          title: Database
          type: boolean
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
        learning:
          anyOf:
          - $ref: '#/components/schemas/Learning'
          - type: 'null'
        recent_recognitions:
          default: 0
          description: recognitions in this process's window (the last 500 at most)
          title: Recent Recognitions
          type: integer
        recent_unknown_rate:
          anyOf:
          - type: number
          - type: 'null'
          description: 'share of them answered known: false (the robot''s ask rate)'
          title: Recent Unknown Rate
        status:
          enum:
          - ready
          - not ready
          title: Status
          type: string
        upgrade:
          anyOf:
          - $ref: '#/components/schemas/Upgrade'
          - type: 'null'
          description: null unless the active version reads another feature pipeline
      required:
      - status
      - database
      - backbone
      - active_version
      title: Ready
      type: object
    RecentRecognition:
      properties:
        confidence:
          title: Confidence
          type: number
        created_at:
          format: date-time
          title: Created At
          type: string
        id:
          title: Id
          type: string
        known:
          anyOf:
          - type: boolean
          - type: 'null'
          description: null for recognitions stored before 0004
          title: Known
        label:
          title: Label
          type: string
        model_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Model Version
        views_url:
          anyOf:
          - type: string
          - type: 'null'
          description: the three views as one PNG, when kept
          title: Views Url
      required:
      - id
      - label
      - confidence
      - model_version
      - created_at
      title: RecentRecognition
      type: object
    Recognition:
      properties:
        confidence:
          title: Confidence
          type: number
        known:
          description: 'false when the object looks like no taught category (novelty above the version''s
            calibrated threshold): ask to be taught; top_k is still given'
          title: Known
          type: boolean
        label:
          title: Label
          type: string
        model_version:
          title: Model Version
          type: integer
        novelty:
          anyOf:
          - type: number
          - type: 'null'
          description: 1 - the largest cosine to a taught example (higher = more novel); null for versions
            learned before novelty models existed (they use the softmax threshold)
          title: Novelty
        novelty_threshold:
          anyOf:
          - type: number
          - type: 'null'
          description: 'the version''s calibrated threshold: known = novelty <= threshold'
          title: Novelty Threshold
        recognition_id:
          anyOf:
          - type: string
          - type: 'null'
          description: pass to POST /v1/correct; null if it could not be stored
          title: Recognition Id
        timings_ms:
          additionalProperties:
            type: number
          title: Timings Ms
          type: object
        top_k:
          items:
            $ref: '#/components/schemas/ScoredLabel'
          title: Top K
          type: array
      required:
      - label
      - confidence
      - known
      - top_k
      - model_version
      - timings_ms
      title: Recognition
      type: object
    RecognitionList:
      properties:
        recognitions:
          items:
            $ref: '#/components/schemas/RecentRecognition'
          title: Recognitions
          type: array
      required:
      - recognitions
      title: RecognitionList
      type: object
    RecognizeBatchIn:
      additionalProperties: false
      properties:
        items:
          items:
            $ref: '#/components/schemas/BatchItemIn'
          minItems: 1
          title: Items
          type: array
        top_k:
          default: 3
          description: how many ranked labels to return per item
          minimum: 1
          title: Top K
          type: integer
      required:
      - items
      title: RecognizeBatchIn
      type: object
    RecognizeBatchOut:
      properties:
        items:
          description: in the order of the request's items
          items:
            $ref: '#/components/schemas/BatchItemOut'
          title: Items
          type: array
      required:
      - items
      title: RecognizeBatchOut
      type: object
    RecognizeIn:
      additionalProperties: false
      properties:
        top_k:
          default: 3
          description: how many ranked labels to return
          minimum: 1
          title: Top K
          type: integer
        views:
          description: 'base64 PNG/JPEG: view_0, view_1, view_2'
          items:
            type: string
          title: Views
          type: array
      required:
      - views
      title: RecognizeIn
      type: object
    ScoredLabel:
      properties:
        label:
          title: Label
          type: string
        score:
          title: Score
          type: number
      required:
      - label
      - score
      title: ScoredLabel
      type: object
    ShadowScore:
      description: 'Live recognitions this API process also answered with the candidate, off the request

        path (``DEN3D_SHADOW_FRACTION``).'
      properties:
        active_version:
          title: Active Version
          type: integer
        agreement:
          anyOf:
          - type: number
          - type: 'null'
          description: share with the same top-1 label
          title: Agreement
        compared:
          title: Compared
          type: integer
      required:
      - compared
      - active_version
      title: ShadowScore
      type: object
    StoredExample:
      properties:
        created_at:
          format: date-time
          title: Created At
          type: string
        held_out:
          description: kept for evaluating candidates; never trained on
          title: Held Out
          type: boolean
        id:
          title: Id
          type: string
        learned_version:
          anyOf:
          - type: integer
          - type: 'null'
          title: Learned Version
        recognition_id:
          anyOf:
          - type: string
          - type: 'null'
          description: the recognition a correct came from
          title: Recognition Id
        source:
          enum:
          - teach
          - correct
          - import
          title: Source
          type: string
        teach_id:
          anyOf:
          - type: string
          - type: 'null'
          description: the teach or correct that stored it (DELETE /v1/teaches/{teach_id})
          title: Teach Id
        views_url:
          anyOf:
          - type: string
          - type: 'null'
          description: a PNG montage of its three views
          title: Views Url
      required:
      - id
      - source
      - held_out
      - created_at
      - learned_version
      title: StoredExample
      type: object
    TeachAccepted:
      properties:
        category:
          title: Category
          type: string
        examples_stored:
          title: Examples Stored
          type: integer
        job:
          anyOf:
          - $ref: '#/components/schemas/Job'
          - type: 'null'
          description: the finished job, with ?wait=true
        job_id:
          title: Job Id
          type: string
        teach_id:
          anyOf:
          - type: string
          - type: 'null'
          description: 'this request''s examples together: DELETE /v1/teaches/{teach_id} forgets them
            in one change (null for a teach stored before teaches had ids)'
          title: Teach Id
      required:
      - job_id
      - category
      - examples_stored
      title: TeachAccepted
      type: object
    TeachIn:
      additionalProperties: false
      properties:
        examples:
          items:
            $ref: '#/components/schemas/ViewsIn'
          minItems: 1
          title: Examples
          type: array
        label:
          maxLength: 64
          minLength: 1
          title: Label
          type: string
      required:
      - label
      - examples
      title: TeachIn
      type: object
    Upgrade:
      description: 'A move to the configured feature pipeline while the active version serves with its
        own

        (service/learning/upgrade.py).'
      properties:
        detail:
          title: Detail
          type: string
        examples:
          description: live stored examples
          title: Examples
          type: integer
        reembedded:
          description: of them, stored under the target pipeline
          title: Reembedded
          type: integer
        serving_pipeline:
          description: its feature identity
          title: Serving Pipeline
          type: string
        serving_version:
          description: the active version, on its own pipeline
          title: Serving Version
          type: integer
        state:
          description: 're-embedding: the worker embeds the kept originals with the new pipeline; learning:
            a head is learned on them and gated; held: the gate held it (activate it to finish); blocked:
            examples kept no originals, see detail'
          enum:
          - re-embedding
          - learning
          - held
          - blocked
          title: State
          type: string
        target_pipeline:
          description: the configured feature identity
          title: Target Pipeline
          type: string
      required:
      - state
      - serving_version
      - serving_pipeline
      - target_pipeline
      - examples
      - reembedded
      - detail
      title: Upgrade
      type: object
    ViewsIn:
      additionalProperties: false
      description: One object as three base64-encoded PNG/JPEG views, about 120 degrees apart.
      properties:
        views:
          description: 'base64 PNG/JPEG: view_0, view_1, view_2'
          items:
            type: string
          title: Views
          type: array
      required:
      - views
      title: ViewsIn
      type: object
  securitySchemes:
    HTTPBearer:
      description: 'Authorization: Bearer <key>'
      scheme: bearer
      type: http
info:
  description: 'Open-ended 3D object recognition: recognize objects from three views, teach new categories
    while running (3D_DEN: a dynamically expandable network head on frozen ImageNet features). Errors
    are RFC 9457 problem details.'
  title: den3d
  version: 0.1.0
openapi: 3.1.0
paths:
  /healthz:
    get:
      description: The process is alive.
      operationId: healthz
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
          description: Successful Response
      summary: Healthz
      tags:
      - health
  /metrics:
    get:
      description: 'Prometheus metrics (rendered from memory at most once a second; database-derived series

        are refreshed by one background thread every ``learning_refresh_s``).'
      operationId: metrics
      responses:
        '200':
          description: Successful Response
      summary: Metrics
      tags:
      - health
  /readyz:
    get:
      description: 'Database reachable, backbone and an active head loaded; ``learning`` reports workers

        and queued jobs without affecting readiness (degraded learning still answers 200).'
      operationId: readyz
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
          description: Successful Response
        '503':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
          description: not ready
      summary: Readyz
      tags:
      - health
  /v1/categories:
    get:
      operationId: listCategories
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/CategoryList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: List Categories
      tags:
      - ops
  /v1/categories/{name}:
    delete:
      operationId: forgetCategory
      parameters:
      - in: path
        name: name
        required: true
        schema:
          maxLength: 64
          minLength: 1
          title: Name
          type: string
      - description: delete the examples outright (views and features), not tombstone them
        in: query
        name: purge
        required: false
        schema:
          default: false
          description: delete the examples outright (views and features), not tombstone them
          title: Purge
          type: boolean
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Forget a category (admin): a new version without it'
      tags:
      - lifecycle
    patch:
      operationId: renameCategory
      parameters:
      - in: path
        name: name
        required: true
        schema:
          maxLength: 64
          minLength: 1
          title: Name
          type: string
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Rename a category (admin): a new version with the new name'
      tags:
      - lifecycle
  /v1/categories/{name}/examples:
    get:
      operationId: listCategoryExamples
      parameters:
      - in: path
        name: name
        required: true
        schema:
          maxLength: 64
          minLength: 1
          title: Name
          type: string
      - in: query
        name: limit
        required: false
        schema:
          default: 50
          maximum: 500
          minimum: 1
          title: Limit
          type: integer
      - in: query
        name: offset
        required: false
        schema:
          default: 0
          maximum: 2147483647
          minimum: 0
          title: Offset
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ExampleList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: A category's stored examples, newest first, with links to their views
      tags:
      - lifecycle
  /v1/categories/{name}/learn:
    post:
      description: 'A category whose examples only versions that are not active learned (its ``state``
        is

        ``not_learned``) is learned into the next version, gated as a teach is.'
      operationId: learnCategory
      parameters:
      - in: path
        name: name
        required: true
        schema:
          maxLength: 64
          minLength: 1
          title: Name
          type: string
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LearnAccepted'
          description: learned (?wait=true)
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/LearnAccepted'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: already learned, or no example to learn
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Learn a category the active version lacks (admin): after a rollback'
      tags:
      - lifecycle
  /v1/categories/{name}/merge:
    post:
      operationId: mergeCategory
      parameters:
      - in: path
        name: name
        required: true
        schema:
          maxLength: 64
          minLength: 1
          title: Name
          type: string
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Merge a category into another (admin): one object heard under two names'
      tags:
      - lifecycle
  /v1/changes:
    get:
      operationId: listChanges
      parameters:
      - in: query
        name: limit
        required: false
        schema:
          default: 50
          maximum: 500
          minimum: 1
          title: Limit
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: List Changes
      tags:
      - lifecycle
  /v1/correct:
    post:
      operationId: correct
      parameters:
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      - description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys are
          scoped to the API key that sent them'
        in: header
        name: Idempotency-Key
        required: false
        schema:
          anyOf:
          - maxLength: 200
            minLength: 1
            pattern: ^[\x21-\x7e]+$
            type: string
          - type: 'null'
          description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys
            are scoped to the API key that sent them'
          title: Idempotency-Key
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/CorrectIn'
        required: true
      responses:
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TeachAccepted'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: recognition unknown/expired
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Correct a recognition (by id, or by resending the views) with the right label
      tags:
      - objects
  /v1/examples/{example_id}:
    delete:
      operationId: forgetExample
      parameters:
      - in: path
        name: example_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Example Id
          type: string
      - description: delete the examples outright (views and features), not tombstone them
        in: query
        name: purge
        required: false
        schema:
          default: false
          description: delete the examples outright (views and features), not tombstone them
          title: Purge
          type: boolean
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Forget one example (admin): never replayed again; its category is re-fitted'
      tags:
      - lifecycle
  /v1/examples/{example_id}/views.png:
    get:
      operationId: getExampleViews
      parameters:
      - in: path
        name: example_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Example Id
          type: string
      responses:
        '200':
          content:
            image/png: {}
          description: 3 views
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Example Views
      tags:
      - lifecycle
  /v1/jobs:
    get:
      operationId: listJobs
      parameters:
      - in: query
        name: limit
        required: false
        schema:
          default: 50
          maximum: 500
          minimum: 1
          title: Limit
          type: integer
      - in: query
        name: status
        required: false
        schema:
          anyOf:
          - enum:
            - queued
            - running
            - succeeded
            - failed
            type: string
          - type: 'null'
          title: Status
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: List Jobs
      tags:
      - ops
  /v1/jobs/{job_id}:
    get:
      operationId: getJob
      parameters:
      - in: path
        name: job_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Job Id
          type: string
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Get Job
      tags:
      - ops
  /v1/models:
    get:
      operationId: listModels
      parameters:
      - in: query
        name: limit
        required: false
        schema:
          default: 100
          maximum: 1000
          minimum: 1
          title: Limit
          type: integer
      - in: query
        name: offset
        required: false
        schema:
          default: 0
          maximum: 2147483647
          minimum: 0
          title: Offset
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: List Models
      tags:
      - ops
  /v1/models/{version}:
    get:
      operationId: getModel
      parameters:
      - description: model version (a canonical decimal integer)
        in: path
        name: version
        required: true
        schema:
          description: model version (a canonical decimal integer)
          ge: 1
          le: 2147483647
          title: Version
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelVersionDetail'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Get Model
      tags:
      - ops
  /v1/models/{version}/activate:
    post:
      operationId: activateModel
      parameters:
      - description: model version (a canonical decimal integer)
        in: path
        name: version
        required: true
        schema:
          description: model version (a canonical decimal integer)
          ge: 1
          le: 2147483647
          title: Version
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelVersionDetail'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Roll back or forward to a version (admin)
      tags:
      - ops
  /v1/models/{version}/discard:
    post:
      operationId: discardModel
      parameters:
      - description: model version (a canonical decimal integer)
        in: path
        name: version
        required: true
        schema:
          description: model version (a canonical decimal integer)
          ge: 1
          le: 2147483647
          title: Version
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelVersionDetail'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the version is active
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Turn down a candidate or held version (admin); its head stays in history
      tags:
      - ops
  /v1/models/{version}/pin:
    delete:
      operationId: unpinModel
      parameters:
      - description: model version (a canonical decimal integer)
        in: path
        name: version
        required: true
        schema:
          description: model version (a canonical decimal integer)
          ge: 1
          le: 2147483647
          title: Version
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelVersionDetail'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Let the retention policy prune a version's weights again (admin)
      tags:
      - ops
    post:
      operationId: pinModel
      parameters:
      - description: model version (a canonical decimal integer)
        in: path
        name: version
        required: true
        schema:
          description: model version (a canonical decimal integer)
          ge: 1
          le: 2147483647
          title: Version
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ModelVersionDetail'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: its weights were pruned
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Keep a version's weights whatever the retention policy says (admin)
      tags:
      - ops
  /v1/recognitions:
    get:
      operationId: listRecognitions
      parameters:
      - in: query
        name: limit
        required: false
        schema:
          default: 50
          maximum: 500
          minimum: 1
          title: Limit
          type: integer
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecognitionList'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: The newest kept recognitions (to review and correct them)
      tags:
      - ops
  /v1/recognitions/{recognition_id}/correction:
    delete:
      operationId: forgetCorrection
      parameters:
      - in: path
        name: recognition_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Recognition Id
          type: string
      - description: delete the examples outright (views and features), not tombstone them
        in: query
        name: purge
        required: false
        schema:
          default: false
          description: delete the examples outright (views and features), not tombstone them
          title: Purge
          type: boolean
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Forget the example a wrong correct of this recognition stored (admin)
      tags:
      - lifecycle
  /v1/recognitions/{recognition_id}/views.png:
    get:
      operationId: getRecognitionViews
      parameters:
      - in: path
        name: recognition_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Recognition Id
          type: string
      responses:
        '200':
          content:
            image/png: {}
          description: the 3 views
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: not found
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Recognition Views
      tags:
      - ops
  /v1/recognize:
    post:
      operationId: recognize
      parameters:
      - description: overrides the body's top_k
        in: query
        name: top_k
        required: false
        schema:
          anyOf:
          - minimum: 1
            type: integer
          - type: 'null'
          description: overrides the body's top_k
          title: Top K
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/RecognizeIn'
          multipart/form-data:
            schema:
              properties:
                top_k:
                  minimum: 1
                  type: integer
                view_0:
                  format: binary
                  type: string
                view_1:
                  format: binary
                  type: string
                view_2:
                  format: binary
                  type: string
              required:
              - view_0
              - view_1
              - view_2
              type: object
        required: true
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Recognition'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Recognize one object from a view triplet
      tags:
      - objects
  /v1/recognize/batch:
    post:
      description: 'Items go through the backbone together and are answered in order; a bad item gets
        its

        own ``error`` (a problem body) and the others are still recognized.'
      operationId: recognizeBatch
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/RecognizeBatchIn'
        required: true
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RecognizeBatchOut'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Recognize several objects of one frame in one call (views or point clouds)
      tags:
      - objects
  /v1/recognize/cloud:
    post:
      operationId: recognizeCloud
      parameters:
      - description: overrides the body's top_k (default 3)
        in: query
        name: top_k
        required: false
        schema:
          anyOf:
          - minimum: 1
            type: integer
          - type: 'null'
          description: overrides the body's top_k (default 3)
          title: Top K
      requestBody:
        content:
          application/json:
            schema:
              additionalProperties: false
              description: One segmented object as N x 3 points (x, y, z), in any unit and any pose.
              properties:
                points:
                  description: '[[x, y, z], ...]'
                  items:
                    items:
                      type: number
                    type: array
                  title: Points
                  type: array
                top_k:
                  default: 3
                  description: how many ranked labels to return
                  minimum: 1
                  title: Top K
                  type: integer
              required:
              - points
              title: CloudIn
              type: object
          application/octet-stream:
            schema:
              format: binary
              type: string
          application/x-npy:
            schema:
              format: binary
              type: string
        description: 'one object''s N x 3 points: raw little-endian float32 (x, y, z per point), a .npy
          file (float or integer (N, 3), or a structured array with x, y, z fields), or JSON'
        required: true
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Recognition'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Recognize one object from its segmented point cloud
      tags:
      - objects
  /v1/teach:
    post:
      operationId: teach
      parameters:
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      - description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys are
          scoped to the API key that sent them'
        in: header
        name: Idempotency-Key
        required: false
        schema:
          anyOf:
          - maxLength: 200
            minLength: 1
            pattern: ^[\x21-\x7e]+$
            type: string
          - type: 'null'
          description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys
            are scoped to the API key that sent them'
          title: Idempotency-Key
      requestBody:
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/TeachIn'
          multipart/form-data:
            schema:
              properties:
                label:
                  type: string
                view_0:
                  format: binary
                  type: string
                view_1:
                  format: binary
                  type: string
                view_2:
                  format: binary
                  type: string
              required:
              - view_0
              - view_1
              - view_2
              - label
              type: object
        required: true
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TeachAccepted'
          description: learned (?wait=true)
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TeachAccepted'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Teach a label with one or more view triplets
      tags:
      - objects
  /v1/teach/cloud:
    post:
      operationId: teachCloud
      parameters:
      - description: or JSON 'label'
        in: query
        name: label
        required: false
        schema:
          anyOf:
          - maxLength: 64
            minLength: 1
            type: string
          - type: 'null'
          description: or JSON 'label'
          title: Label
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      - description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys are
          scoped to the API key that sent them'
        in: header
        name: Idempotency-Key
        required: false
        schema:
          anyOf:
          - maxLength: 200
            minLength: 1
            pattern: ^[\x21-\x7e]+$
            type: string
          - type: 'null'
          description: 'retry-safe key (printable ASCII, no spaces): a retry replays the answer; keys
            are scoped to the API key that sent them'
          title: Idempotency-Key
      requestBody:
        content:
          application/json:
            schema:
              additionalProperties: false
              properties:
                label:
                  anyOf:
                  - maxLength: 64
                    minLength: 1
                    type: string
                  - type: 'null'
                  description: or ?label=
                  title: Label
                points:
                  description: '[[x, y, z], ...]'
                  items:
                    items:
                      type: number
                    type: array
                  title: Points
                  type: array
              required:
              - points
              title: TeachCloudIn
              type: object
          application/octet-stream:
            schema:
              format: binary
              type: string
          application/x-npy:
            schema:
              format: binary
              type: string
        description: 'one object''s N x 3 points: raw little-endian float32 (x, y, z per point), a .npy
          file (float or integer (N, 3), or a structured array with x, y, z fields), or JSON'
        required: true
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TeachAccepted'
          description: learned (?wait=true)
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/TeachAccepted'
          description: Successful Response
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no model yet / conflict
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: Teach a label with one object's segmented point cloud
      tags:
      - objects
  /v1/teaches/{teach_id}:
    delete:
      description: '``teach_id`` is in the teach''s (or correct''s) answer and on each stored example.'
      operationId: forgetTeach
      parameters:
      - in: path
        name: teach_id
        required: true
        schema:
          maxLength: 64
          pattern: ^[A-Za-z0-9-]{1,64}$
          title: Teach Id
          type: string
      - description: delete the examples outright (views and features), not tombstone them
        in: query
        name: purge
        required: false
        schema:
          default: false
          description: delete the examples outright (views and features), not tombstone them
          title: Purge
          type: boolean
      - description: block until the learning job has finished
        in: query
        name: wait
        required: false
        schema:
          default: false
          description: block until the learning job has finished
          title: Wait
          type: boolean
      responses:
        '200':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: applied (?wait=true), or already made
        '202':
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/ChangeAccepted'
          description: recorded; the new version is being made
        '400':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: malformed body (cannot be parsed as its Content-Type)
        '401':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: missing or unknown API key
        '403':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: the key's role is too low
        '404':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: no such category or example
        '409':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: would leave fewer than two categories / name taken
        '413':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: body or image too large
        '415':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: unsupported Content-Type
        '422':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: invalid input (with the reason)
        '429':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: too many failed key checks from this address, or the key is over its rate (DEN3D_RATE_LIMIT_PER_KEY);
            Retry-After
        '503':
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: database unavailable or busy (Retry-After)
      security:
      - HTTPBearer: []
      summary: 'Forget every example one teach stored (admin): one change, one new version'
      tags:
      - lifecycle
