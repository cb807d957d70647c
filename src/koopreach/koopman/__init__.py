"""Koopman core (layer 2): bases, spectrum, eigenfunction fit, conjugacy, pull-back guess,
modes, flows."""
