"""Koopman core (layer 2): bases, spectrum, eigenfunction fit, conjugacy, modes, flows."""
