"""Systems (layer 1): batched vector fields of python-control systems, and vehicle models."""
