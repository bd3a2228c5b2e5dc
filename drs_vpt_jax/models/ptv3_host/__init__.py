"""Host-side (NumPy) structure of point clouds for the Sonata/PTv3 encoder.

Built in the data pipeline or by the inference API, never under jit (DESIGN.md): grid
sampling, space-filling-curve serialization, and (to come) patch, neighbour and pooling tables.
"""
