"""Open-ended evaluation of den3d: datasets, the paper's protocol done right, baselines, metrics.

The pieces, in the order data flows through them:

* :mod:`models.evaluation.datasets` / :mod:`models.evaluation.synthetic`: view triplets with a
  category, an instance and a train/test split (folder layout, COIL-100/20, ModelNet40 MVCNN,
  synthetic 3D shape families);
* :mod:`models.evaluation.features`: backbone features, computed once per (dataset, backbone
  identity) and cached on disk;
* :mod:`models.evaluation.methods`: the learners compared (DEN and the baselines);
* :mod:`models.evaluation.protocol`: one category per task, seeded orders shared by all methods,
  test data used only to measure;
* :mod:`models.evaluation.metrics` and :mod:`models.evaluation.report`: GCA, APA, forgetting,
  BWT... and report.json / report.md / plots.
"""
