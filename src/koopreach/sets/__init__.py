"""Sets (layer 3): the Set protocol, convex and level sets, projections, shifts and unions."""
