"""Host-side (NumPy) structure of point clouds for the Sonata/PTv3 encoder.

Built in the data pipeline or by the inference API, never under jit (DESIGN.md): grid
sampling, space-filling-curve serialization, patch, neighbour and pooling tables, padding to
static buckets, and the trunk's point tokens.
"""
