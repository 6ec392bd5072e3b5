"""Models, one folder each. :mod:`surgkit.models.registry` maps CLI names to them."""
