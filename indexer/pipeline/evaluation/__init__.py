"""`barkid eval`: the thesis's retrieval protocol, its datasets, metrics, fusion and report.

No imports here, so that `barkid align` can read `datasets` without the scoring's dependencies."""
