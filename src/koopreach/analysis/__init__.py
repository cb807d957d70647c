"""Analyses (layer 5): safety bounds, sensitivity, time-domain tubes, road-event envelopes."""
