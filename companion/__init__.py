"""formation companion: the pure control core (model, sets, graph, local problem, scheme) and
the per-vehicle runtime. Only ``runtime.py`` and its bases (``runtime_links.py``,
``runtime_startup.py``, ``runtime_status.py``) touch I/O; everything else is arrays in, arrays out.
"""
