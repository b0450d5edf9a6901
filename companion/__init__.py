"""formation companion: the pure control core (model, sets, graph, local problem, scheme) and
the per-vehicle runtime. Only ``runtime.py`` touches I/O; everything else is arrays in, arrays out.
"""
