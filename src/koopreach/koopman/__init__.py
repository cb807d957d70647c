"""Koopman core (layer 2): polynomial bases, spectrum, eigenfunction fit, conjugacy, modes, flows."""
