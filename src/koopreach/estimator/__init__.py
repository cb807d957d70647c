"""Estimator (layer 4): KoopmanReach, its fits, reachable sets, unions, guarantees, files."""
