"""Evaluation of a build: model measures (compactness, generalization, specificity of the shape,
texture and combined models) and registration measures, as the report `facecli evaluate`
writes to OUT/evaluation.json (layout: docs/evaluation.md).

    measures.py       compactness, generalization, specificity (scalismo's ModelMetrics)
    search.py         mean per-point distances; the exact, bounded nearest-example search
    stream.py         a part's training data, read once by runs into scratch files and swept
                      block by block of points (bounded memory, docs/scale.md)
    outliers.py       the outlier scans: robust thresholds, leave-one-out Mahalanobis distance
    registration.py   closest-point step, border and hole shares, uniformity, true error
    segmentation.py   segment's face labels against true ones (raw scans): IoU, near landmarks
    report.py         evaluate_build: the report from the build's arrays; its JSON and table

Arrays (or archive members read by runs) in, dicts out; nothing here prints or writes files
(stream.py keeps unlinked scratch files in TMPDIR).
"""

__all__ = ["evaluate_build", "table", "to_json"]


def __getattr__(name):  # the report on first use: `facecli.evaluate.measures` alone stays light
    if name in __all__:
        from facecli.evaluate import report

        return getattr(report, name)
    raise AttributeError(f"module 'facecli.evaluate' has no attribute {name!r}")
