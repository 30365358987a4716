"""The recognition runtime: the core (recognize / teach / correct), the active head, micro-batching,
the recognition log, shadow scoring, the catalog of jobs and versions, undo as changes, labels and
the feature pipelines a process serves with."""
