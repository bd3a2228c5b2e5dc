"""Data: the sample schema, dataset readers, synthetic scenes, host transforms, covisibility and
Grain pipelines. Host-side NumPy only; nothing here imports the models (the Sonata structure is
built by a function the caller passes to the pipeline)."""
