"""Data: the sample schema, scan and image I/O, host transforms, covisibility, synthetic scenes
and their cache, the source registry (`sources.make_source`), Grain pipelines and two commands
(`inspect`, `precompute`); the dataset readers are `data/readers/` (its docstring is the
contract a reader fulfils). Host-side NumPy only; nothing here imports the models (the Sonata
structure is built by a function the caller passes to the pipeline)."""
